# Long-sleeved T-shirt: the long sleeves are folded onto the body first, then the shirt is
# folded from the shoulders onto the hem. If the sleeves cannot both be found (one sleeve is
# tucked under), a one-arm plan folds the body first.
category: long_T-shirt
description: Sleeves to the centre, then shoulders onto the hem; one-arm fallback.
min_confidence: 0.3
plans:
  - id: sleeves_then_half
    steps:
      - { id: grasp_sleeves, prompt: grasp_sleeve, arms: both, regions: 2, action: grasp, retries: 1 }
      - { id: sleeves_to_center, prompt: put_center, arms: both, regions: 2, action: place, continues: grasp_sleeves }
      - { id: grasp_shoulders, prompt: grasp_shoulder, arms: both, regions: 2, action: grasp, after: [sleeves_to_center] }
      - { id: shoulders_to_hem, prompt: put_hem, arms: both, regions: 2, action: place, continues: grasp_shoulders }
    goal:
      description: Sleeves on the body, then folded in half from the shoulders onto the hem.
      ideal:
        - { line: right_side, moving: outside }
        - { line: left_side, moving: outside }
        - { line: horizontal_centre, moving: top }
      success: { coverage_max: 0.55, iou_min: 0.55, layers_median_min: 2, area_change_max: 0.05 }
  - id: half_first
    description: Fold the body in half first, then bring the visible sleeve in with one arm.
    steps:
      - { id: grasp_shoulders_b, prompt: grasp_shoulder, arms: both, regions: 2, action: grasp }
      - { id: shoulders_to_hem_b, prompt: put_hem, arms: both, regions: 2, action: place, continues: grasp_shoulders_b }
      - { id: grasp_sleeve_b, prompt: grasp_sleeve, arms: either, regions: 1, action: grasp, after: [shoulders_to_hem_b], optional: true }
      - { id: sleeve_to_center_b, prompt: put_center, arms: either, regions: 1, action: place, continues: grasp_sleeve_b }
    goal:
      description: Folded in half from the shoulders onto the hem.
      ideal:
        - { line: horizontal_centre, moving: top }
      success: { coverage_max: 0.65, iou_min: 0.6, layers_median_min: 2, area_change_max: 0.05 }
