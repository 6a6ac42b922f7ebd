# Shorts, two alternative plans. Plan A picks the two right regions and places them on the
# two left ones (right to left). Plan B folds top to bottom: the waist onto the legs. Plan A
# needs a confident grounding of both right regions; otherwise the planner takes plan B.
category: shorts
description: A) right regions onto left regions; B) waist onto the legs.
plans:
  - id: A
    preference: 0
    steps:
      - { id: pick_right, prompt: pick, arms: both, regions: 2, action: grasp, side: right, min_confidence: 0.5 }
      - { id: place_left, prompt: place, arms: both, regions: 2, action: place, side: left, continues: pick_right, min_confidence: 0.5 }
    goal:
      description: The right leg laid on the left one.
      ideal: [{ line: vertical_centre, moving: right }]
      success: { coverage_max: 0.65, iou_min: 0.65, layers_median_min: 2, area_change_max: 0.05 }
  - id: B
    preference: 1
    steps:
      - { id: grasp_waist, prompt: grasp_pantswaist, arms: both, regions: 2, action: grasp, side: top, min_confidence: 0.3, retries: 1 }
      - { id: waist_to_legs, prompt: put_pantslegs, arms: both, regions: 2, action: place, side: bottom, continues: grasp_waist, min_confidence: 0.3 }
    goal:
      description: The waist folded onto the legs.
      ideal: [{ line: horizontal_centre, moving: top }]
      success: { coverage_max: 0.65, iou_min: 0.65, layers_median_min: 2, area_change_max: 0.05 }
