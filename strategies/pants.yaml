# Long pants: first the waist down onto the legs, each arm taking the waist corner on its own
# side, then the folded pants right onto left by two hands. Legs first, the waist would have
# to come down by one hand: folded, the waist is half as wide, too narrow for two hands side by
# side, and one hand dragging one corner leaves the other behind. Waist first, both folds are
# taken by two hands at corners a hand's width apart or more.
category: pants
description: The waist onto the legs, then the right half onto the left.
min_confidence: 0.3
plans:
  - id: waist_then_legs
    steps:
      - { id: grasp_waist, prompt: grasp_pantswaist, arms: both, regions: 2, action: grasp, side: top, retries: 1 }
      - { id: waist_to_legs, prompt: put_pantslegs, arms: both, regions: 2, action: place, side: bottom, continues: grasp_waist }
      - { id: pick_right, prompt: pick, arms: both, regions: 2, action: grasp, side: right, after: [waist_to_legs], retries: 1 }
      - { id: place_left, prompt: place, arms: both, regions: 2, action: place, side: left, continues: pick_right }
    goal:
      description: The waist on the legs, then the right half on the left.
      ideal:
        - { line: horizontal_centre, moving: top }
        - { line: vertical_centre, moving: right }
      success: { coverage_max: 0.4, iou_min: 0.45, layers_median_min: 3, area_change_max: 0.05 }
