# Curtains: straightened by pulling the bottom corners, then folded right to left and top
# to bottom like a large towel. Pulling is optional: a flat curtain needs none.
category: curtains
description: Optional straightening pull, then right onto left and top onto bottom.
min_confidence: 0.3
plans:
  - id: straighten_and_fold
    steps:
      - { id: pull_flat, prompt: pull, arms: both, regions: 2, action: pull, side: bottom, optional: true, min_confidence: 0.5 }
      - { id: pick_right, prompt: pick, arms: both, regions: 2, action: grasp, side: right, after: [pull_flat], retries: 1 }
      - { id: place_left, prompt: place, arms: both, regions: 2, action: place, side: left, continues: pick_right }
      - { id: pick_top, prompt: pick, arms: both, regions: 2, action: grasp, side: top, after: [place_left] }
      - { id: place_bottom, prompt: place, arms: both, regions: 2, action: place, side: bottom, continues: pick_top }
    goal:
      description: Folded in quarters.
      ideal:
        - { line: vertical_centre, moving: right }
        - { line: horizontal_centre, moving: top }
      success: { coverage_max: 0.4, iou_min: 0.5, layers_median_min: 3, area_change_max: 0.05 }
  - id: clip_up
    description: Hang the curtain by clipping its top edge.
    steps:
      - { id: grasp_top, prompt: pick, arms: both, regions: 2, action: grasp, side: top }
      - { id: clip_top, prompt: clip, arms: both, regions: 2, action: clip, continues: grasp_top }
    goal:
      description: Hung over the rail by its top edge.
      success: { lifted_min: 0.5 }
