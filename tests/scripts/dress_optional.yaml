# The dress has no visible sleeves: the optional sleeve grasp is skipped, and so is the
# place that continues it; the shoulder fold still runs. The first shoulder grounding is
# weak and is retried on a new frame.
size: [64, 64]
prompts:
  grasp_sleeve: [{ blobs: [{ x: 8, y: 20, sigma: 3, peak: 0.15 }] }]
  grasp_shoulder:
    - { confidence: 0.1, blobs: [{ x: 22, y: 12, sigma: 3, peak: 0.1 }] }
    - { blobs: [{ x: 22, y: 12, sigma: 3, peak: 0.8 }, { x: 42, y: 12, sigma: 3, peak: 0.78 }] }
  put_hem: [{ blobs: [{ x: 22, y: 54, sigma: 3, peak: 0.7 }, { x: 42, y: 54, sigma: 3, peak: 0.7 }] }]
