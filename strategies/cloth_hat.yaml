# Soft cloth hat (beanie, bucket hat): folded in half right onto left, then placed.
category: cloth_hat
description: Fold right onto left; fallback grasp and place with one arm.
min_confidence: 0.3
plans:
  - id: fold_half
    steps:
      - { id: pick_right, prompt: pick, arms: either, regions: 1, action: grasp, side: right }
      - { id: place_left, prompt: place, arms: either, regions: 1, action: place, side: left, continues: pick_right }
  - id: tidy
    steps:
      - { id: grasp_hat, prompt: grasp_hat, arms: either, regions: 1, action: grasp }
      - { id: place_hat, prompt: place, arms: either, regions: 1, action: place, continues: grasp_hat }
