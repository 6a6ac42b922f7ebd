# No tissue sheet sticks out of the box: three weak groundings (1 + 2 retries), then the only
# plan is abandoned and the run fails with the reason.
size: [64, 64]
prompts:
  pull_out: [{ confidence: 0.05, blobs: [{ x: 32, y: 30, sigma: 3, peak: 0.05 }] }]
