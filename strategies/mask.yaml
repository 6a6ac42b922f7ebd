# Face mask: taken by one ear loop and hung on a hook by it; fallback both ear loops taken
# at once and the mask laid flat at its place.
category: mask
description: Grasp a strap and hang the mask on a hook; fallback grasp both straps, place flat.
min_confidence: 0.3
plans:
  - id: hang_by_strap
    steps:
      - { id: grasp_strap, prompt: grasp_strap, arms: either, regions: 1, action: grasp }
      - { id: hang_mask, prompt: hang, arms: either, regions: 1, action: hang, continues: grasp_strap }
    goal:
      description: Hung on a hook by an ear loop.
      success: { lifted_min: 0.5 }
  - id: lay_flat
    steps:
      - { id: grasp_straps, prompt: grasp_strap, arms: both, regions: 2, action: grasp }
      - { id: place_mask, prompt: place, arms: both, regions: 2, action: place, continues: grasp_straps }
    goal:
      description: Picked up by its straps and laid flat elsewhere.
      success: { moved_min: 0.08, iou_aligned_min: 0.6, area_change_max: 0.05 }
