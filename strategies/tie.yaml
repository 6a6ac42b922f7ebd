# Necktie: rolled up from the narrow end; fallback hung by its middle.
category: tie
description: Roll from the tip; fallback hang.
min_confidence: 0.3
plans:
  - id: roll
    steps:
      - { id: roll_tie, prompt: roll, arms: either, regions: 1, action: roll, retries: 1 }
    goal:
      description: Rolled up from the tip (a fold of the tip over onto the body, 0.3 of its length).
      ideal:
        - { horizontal_at: 0.7, moving: bottom }
      success: { coverage_max: 0.8, iou_min: 0.7, area_change_max: 0.05 }
  - id: hang
    steps:
      - { id: pick_tie, prompt: pick, arms: either, regions: 1, action: grasp }
      - { id: hang_tie, prompt: hang, arms: either, regions: 1, action: hang, continues: pick_tie }
    goal:
      description: Hung over the rail.
      success: { lifted_min: 0.5 }
