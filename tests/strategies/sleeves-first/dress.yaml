# The dress with its sleeves brought to the centre (optional: many dresses have none) before
# it is folded from the shoulders onto the hem: the plan the shipped strategy tries second,
# alone, for the tests that need the sleeves folded in first.
category: dress
description: Optional sleeves to the centre, then shoulders onto the hem.
min_confidence: 0.3
plans:
  - id: sleeves_then_half
    steps:
      - { id: grasp_sleeves, prompt: grasp_sleeve, arms: both, regions: 2, action: grasp, optional: true, min_confidence: 0.4 }
      - { id: sleeves_to_center, prompt: put_center, arms: both, regions: 2, action: place, continues: grasp_sleeves }
      # The sleeves folded in bunch the cloth at the shoulders: a grasp there may miss twice,
      # and is tried a third time further in.
      - { id: grasp_shoulders, prompt: grasp_shoulder, arms: both, regions: 2, action: grasp, after: [sleeves_to_center], retries: 2 }
      - { id: shoulders_to_hem, prompt: put_hem, arms: both, regions: 2, action: place, continues: grasp_shoulders }
    goal:
      description: Sleeves on the body, then folded in half from the shoulders onto the hem.
      ideal:
        - { line: right_side, moving: outside }
        - { line: left_side, moving: outside }
        - { line: horizontal_centre, moving: top }
      success: { coverage_max: 0.6, iou_min: 0.55, layers_median_min: 2, area_change_max: 0.05 }
