category: towel
plans:
  - id: fold
    steps:
      - { id: pick_right, prompt: pick, arms: both, regions: 2, action: grasp }
      - { id: pick_right, prompt: place, arms: both, regions: 2, action: place }
