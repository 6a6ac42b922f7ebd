# Towel: folded right to left, then top to bottom (the convention for symmetric objects).
category: towel
description: Right half onto the left, then the top half onto the bottom.
min_confidence: 0.3
plans:
  - id: quarter_fold
    steps:
      - { id: pick_right, prompt: pick, arms: both, regions: 2, action: grasp, side: right, retries: 1 }
      - { id: place_left, prompt: place, arms: both, regions: 2, action: place, side: left, continues: pick_right }
      - { id: pick_top, prompt: pick, arms: both, regions: 2, action: grasp, side: top, after: [place_left], retries: 1 }
      - { id: place_bottom, prompt: place, arms: both, regions: 2, action: place, side: bottom, continues: pick_top }
goal:
  description: Folded in quarters, its layers stacked.
  ideal:
    - { line: vertical_centre, moving: right }
    - { line: horizontal_centre, moving: top }
  success: { coverage_max: 0.4, iou_min: 0.5, layers_median_min: 3, area_change_max: 0.05 }
