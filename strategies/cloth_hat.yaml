# Soft cloth hat (beanie, bucket hat): folded in half right onto left, then placed.
category: cloth_hat
description: Fold right onto left with both arms; fallback grasp and place with one arm.
min_confidence: 0.3
plans:
  - id: fold_half
    steps:
      - { id: pick_right, prompt: pick, arms: both, regions: 2, action: grasp, side: right, retries: 1 }
      - { id: place_left, prompt: place, arms: both, regions: 2, action: place, side: left, continues: pick_right }
    goal:
      description: Folded in half, right onto left.
      ideal:
        - { line: vertical_centre, moving: right }
      success: { coverage_max: 0.7, iou_min: 0.6, layers_median_min: 2, area_change_max: 0.05 }
  - id: tidy
    steps:
      - { id: grasp_hat, prompt: grasp_hat, arms: either, regions: 1, action: grasp }
      - { id: place_hat, prompt: place, arms: either, regions: 1, action: place, continues: grasp_hat }
    goal:
      description: Picked up and laid down again elsewhere, in shape.
      success: { moved_min: 0.08, iou_aligned_min: 0.6, area_change_max: 0.05 }
