# Every step grounds confidently: the single plan completes.
size: [64, 64]
prompts:
  grasp_sleeve: [{ blobs: [{ x: 8, y: 20, sigma: 3, peak: 0.9 }, { x: 56, y: 20, sigma: 3, peak: 0.85 }] }]
  put_center: [{ blobs: [{ x: 26, y: 32, sigma: 3, peak: 0.8 }, { x: 38, y: 32, sigma: 3, peak: 0.8 }] }]
  grasp_shoulder: [{ blobs: [{ x: 22, y: 12, sigma: 3, peak: 0.75 }, { x: 42, y: 12, sigma: 3, peak: 0.7 }] }]
  put_hem: [{ blobs: [{ x: 22, y: 54, sigma: 3, peak: 0.7 }, { x: 42, y: 54, sigma: 3, peak: 0.72 }] }]
