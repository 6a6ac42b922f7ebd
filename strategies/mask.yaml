# Face mask: both ear straps taken at once and the mask laid flat at its place; fallback
# hang it by one strap.
category: mask
description: Grasp both straps, place flat; fallback hang by a strap.
min_confidence: 0.3
plans:
  - id: lay_flat
    steps:
      - { id: grasp_straps, prompt: grasp_strap, arms: both, regions: 2, action: grasp }
      - { id: place_mask, prompt: place, arms: both, regions: 2, action: place, continues: grasp_straps }
    goal:
      description: Picked up by its straps and laid flat elsewhere.
      success: { moved_min: 0.08, iou_aligned_min: 0.6, area_change_max: 0.05 }
  - id: hang_by_strap
    steps:
      - { id: grasp_strap, prompt: grasp_strap, arms: either, regions: 1, action: grasp }
      - { id: hang_mask, prompt: hang, arms: either, regions: 1, action: hang, continues: grasp_strap }
    goal:
      description: Hung over the rail by a strap.
      success: { lifted_min: 0.5 }
