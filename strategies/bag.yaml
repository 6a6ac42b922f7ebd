# Tote or shoulder bag: taken by its strap and hung on a hook; fallback picked by the body
# and placed.
category: bag
description: Grasp the strap and hang the bag; fallback pick and place.
min_confidence: 0.3
plans:
  - id: hang
    steps:
      - { id: grasp_strap, prompt: grasp_strap, arms: either, regions: 1, action: grasp, retries: 1 }
      - { id: hang_bag, prompt: hang, arms: either, regions: 1, action: hang, continues: grasp_strap }
    goal:
      description: Hung off the table, on a hook by its strap (or over the rail where no loop was taken).
      success: { lifted_min: 0.5 }
  - id: pick_place
    steps:
      - { id: pick_bag, prompt: pick, arms: either, regions: 1, action: grasp }
      - { id: place_bag, prompt: place, arms: either, regions: 1, action: place, continues: pick_bag }
    goal:
      description: Picked up and laid down again elsewhere, flat.
      success: { moved_min: 0.08, iou_aligned_min: 0.6, area_change_max: 0.05 }
