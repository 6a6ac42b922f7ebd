# Long pants: first one leg onto the other (pick on the right, place on the left), then the
# folded pants from the waist down onto the legs, by one hand: folded, the waist is half as
# wide, too narrow for two hands side by side, and its two corners lie on each other.
category: pants
description: Right leg onto the left leg, then the waist onto the legs.
min_confidence: 0.3
plans:
  - id: legs_then_waist
    steps:
      - { id: pick_right_leg, prompt: pick, arms: both, regions: 2, action: grasp, side: right, retries: 1 }
      - { id: place_on_left_leg, prompt: place, arms: both, regions: 2, action: place, side: left, continues: pick_right_leg }
      - { id: grasp_waist, prompt: grasp_pantswaist, arms: either, regions: 1, action: grasp, after: [place_on_left_leg], retries: 1 }
      - { id: waist_to_legs, prompt: put_pantslegs, arms: either, regions: 1, action: place, continues: grasp_waist }
    goal:
      description: Right leg on the left, then the waist onto the legs.
      ideal:
        - { line: vertical_centre, moving: right }
        - { line: horizontal_centre, moving: top }
      success: { coverage_max: 0.4, iou_min: 0.45, layers_median_min: 3, area_change_max: 0.05 }
