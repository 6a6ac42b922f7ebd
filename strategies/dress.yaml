# Dress: folded from the shoulders onto the hem; its short sleeves come down onto the skirt
# with the fold. Brought to the centre first, the short sleeves drew the shoulders in and up
# into a peak, and the fold from there missed the hem (5 of 10 seeds on a fresh range reached
# the goal that way, 7 of 10 this way). Where the shoulders cannot be taken, a second plan
# brings the sleeves to the centre first (optional: many dresses have none).
category: dress
description: Shoulders onto the hem, the short sleeves coming down with them; sleeves first as a fallback.
min_confidence: 0.3
plans:
  - id: half
    steps:
      - { id: grasp_shoulders, prompt: grasp_shoulder, arms: both, regions: 2, action: grasp, retries: 2 }
      - { id: shoulders_to_hem, prompt: put_hem, arms: both, regions: 2, action: place, continues: grasp_shoulders }
    goal:
      description: Folded in half from the shoulders onto the hem, the sleeves on the body.
      ideal:
        - { line: right_side, moving: outside }
        - { line: left_side, moving: outside }
        - { line: horizontal_centre, moving: top }
      success: { coverage_max: 0.6, iou_min: 0.55, layers_median_min: 2, area_change_max: 0.05 }
  - id: sleeves_then_half
    description: The sleeves to the centre first, then the shoulders onto the hem.
    steps:
      - { id: grasp_sleeves_b, prompt: grasp_sleeve, arms: both, regions: 2, action: grasp, optional: true, min_confidence: 0.4 }
      - { id: sleeves_to_center_b, prompt: put_center, arms: both, regions: 2, action: place, continues: grasp_sleeves_b }
      # The sleeves folded in bunch the cloth at the shoulders: a grasp there may miss twice,
      # and is tried a third time further in.
      - { id: grasp_shoulders_b, prompt: grasp_shoulder, arms: both, regions: 2, action: grasp, after: [sleeves_to_center_b], retries: 2 }
      - { id: shoulders_to_hem_b, prompt: put_hem, arms: both, regions: 2, action: place, continues: grasp_shoulders_b }
    goal:
      description: Sleeves on the body, then folded in half from the shoulders onto the hem.
      ideal:
        - { line: right_side, moving: outside }
        - { line: left_side, moving: outside }
        - { line: horizontal_centre, moving: top }
      success: { coverage_max: 0.6, iou_min: 0.55, layers_median_min: 2, area_change_max: 0.05 }
