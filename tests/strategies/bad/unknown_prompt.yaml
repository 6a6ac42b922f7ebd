category: short_T-shirt
plans:
  - id: fold
    steps:
      - { id: grasp_sleeves, prompt: grasp_sleve, arms: both, regions: 2, action: grasp }
