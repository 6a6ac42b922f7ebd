# Hat with a brim: taken by the brim with one arm and hung on its hook; if no hook is
# grounded, it is placed on the shelf instead.
category: hat
description: Grasp the brim, hang it; fallback place it.
min_confidence: 0.3
plans:
  - id: hang
    steps:
      - { id: grasp_brim, prompt: grasp_hat, arms: either, regions: 1, action: grasp, retries: 1 }
      - { id: hang_hat, prompt: hang, arms: either, regions: 1, action: hang, continues: grasp_brim }
    goal:
      description: Hung over the rail by its brim.
      success: { lifted_min: 0.5 }
  - id: shelve
    steps:
      - { id: grasp_brim_b, prompt: grasp_hat, arms: either, regions: 1, action: grasp }
      - { id: place_hat, prompt: place, arms: either, regions: 1, action: place, continues: grasp_brim_b }
    goal:
      description: Picked up and laid down again elsewhere, in shape.
      success: { moved_min: 0.08, iou_aligned_min: 0.6, area_change_max: 0.05 }
