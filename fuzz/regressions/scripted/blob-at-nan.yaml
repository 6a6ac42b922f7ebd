size: [8, 8]
prompts:
  pick:
    - blobs: [{ x: .nan, y: 1 }]
