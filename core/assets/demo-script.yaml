# Demo answers of the scripted plugin for every AGDDO15 prompt, on a 224x224 view of a
# flat-laid object centred in the image. Two blobs where a step takes two regions.
size: [224, 224]
prompts:
  grasp_sleeve:  [{ blobs: [{ x: 36, y: 70, sigma: 9, peak: 0.92 }, { x: 188, y: 70, sigma: 9, peak: 0.9 }] }]
  put_center:    [{ blobs: [{ x: 92, y: 112, sigma: 10, peak: 0.85 }, { x: 132, y: 112, sigma: 10, peak: 0.84 }] }]
  grasp_shoulder: [{ blobs: [{ x: 78, y: 52, sigma: 9, peak: 0.88 }, { x: 146, y: 52, sigma: 9, peak: 0.87 }] }]
  put_hem:       [{ blobs: [{ x: 80, y: 180, sigma: 10, peak: 0.83 }, { x: 144, y: 180, sigma: 10, peak: 0.82 }] }]
  grasp_pantswaist: [{ blobs: [{ x: 80, y: 48, sigma: 9, peak: 0.86 }, { x: 144, y: 48, sigma: 9, peak: 0.85 }] }]
  put_pantslegs: [{ blobs: [{ x: 84, y: 186, sigma: 10, peak: 0.8 }, { x: 140, y: 186, sigma: 10, peak: 0.8 }] }]
  pick:          [{ blobs: [{ x: 170, y: 60, sigma: 9, peak: 0.9 }, { x: 170, y: 164, sigma: 9, peak: 0.88 }] }]
  place:         [{ blobs: [{ x: 54, y: 60, sigma: 10, peak: 0.86 }, { x: 54, y: 164, sigma: 10, peak: 0.85 }] }]
  grasp_strap:   [{ blobs: [{ x: 60, y: 96, sigma: 8, peak: 0.84 }, { x: 164, y: 96, sigma: 8, peak: 0.83 }] }]
  grasp_hat:     [{ blobs: [{ x: 112, y: 150, sigma: 9, peak: 0.87 }] }]
  hang:          [{ blobs: [{ x: 112, y: 30, sigma: 8, peak: 0.8 }] }]
  clip:          [{ blobs: [{ x: 70, y: 28, sigma: 8, peak: 0.78 }, { x: 154, y: 28, sigma: 8, peak: 0.77 }] }]
  pull:          [{ blobs: [{ x: 70, y: 196, sigma: 9, peak: 0.7 }, { x: 154, y: 196, sigma: 9, peak: 0.7 }] }]
  pull_out:      [{ blobs: [{ x: 112, y: 100, sigma: 8, peak: 0.9 }] }]
  roll:          [{ blobs: [{ x: 112, y: 190, sigma: 10, peak: 0.82 }] }]
