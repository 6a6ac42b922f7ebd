# Sleeveless top (vest, tank top): no sleeves to fold, so the top is folded from the
# shoulder straps down onto the hem; a side fold (right onto left) is the fallback.
category: cloth_sleeveless
description: Shoulders onto the hem; fallback right half onto the left.
min_confidence: 0.3
plans:
  - id: top_to_bottom
    steps:
      - { id: grasp_shoulders, prompt: grasp_shoulder, arms: both, regions: 2, action: grasp, retries: 1 }
      - { id: shoulders_to_hem, prompt: put_hem, arms: both, regions: 2, action: place, continues: grasp_shoulders }
    goal:
      description: Folded in half from the shoulders onto the hem.
      ideal:
        - { line: horizontal_centre, moving: top }
      success: { coverage_max: 0.65, iou_min: 0.65, layers_median_min: 2, area_change_max: 0.05 }
  - id: right_to_left
    steps:
      - { id: pick_right, prompt: pick, arms: both, regions: 2, action: grasp, side: right }
      - { id: place_left, prompt: place, arms: both, regions: 2, action: place, side: left, continues: pick_right }
    goal:
      description: Folded in half, right onto left.
      ideal:
        - { line: vertical_centre, moving: right }
      success: { coverage_max: 0.65, iou_min: 0.65, layers_median_min: 2, area_change_max: 0.05 }
