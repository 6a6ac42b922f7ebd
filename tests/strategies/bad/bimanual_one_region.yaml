category: towel
plans:
  - id: fold
    steps:
      - { id: pick_right, prompt: pick, arms: both, regions: 1, action: grasp }
