size: [100000, 100000]
prompts:
  pick:
    - blobs: [{ x: 1, y: 1 }]
