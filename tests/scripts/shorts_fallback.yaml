# Plan A's `pick` grounds with confidence 0.3, below its 0.5: the planner takes plan B.
size: [64, 64]
prompts:
  pick: [{ confidence: 0.3, blobs: [{ x: 48, y: 20, sigma: 3, peak: 0.3 }, { x: 48, y: 44, sigma: 3, peak: 0.28 }] }]
  place: [{ blobs: [{ x: 16, y: 20, sigma: 3, peak: 0.9 }] }]
  grasp_pantswaist: [{ blobs: [{ x: 22, y: 10, sigma: 3, peak: 0.8 }, { x: 42, y: 10, sigma: 3, peak: 0.8 }] }]
  put_pantslegs: [{ blobs: [{ x: 22, y: 56, sigma: 3, peak: 0.7 }, { x: 42, y: 56, sigma: 3, peak: 0.7 }] }]
