# Curtains: straightened by pulling the bottom corners, then folded top onto bottom, each arm
# taking the far corner on its own side, and the half right onto left. A curtain is wider than
# the arms reach across: right onto left first, one arm would carry the far corner beyond its
# reach, or lay the near one beside its base. Pulling is optional: a flat curtain needs none.
category: curtains
description: Optional straightening pull, then top onto bottom and right onto left.
min_confidence: 0.3
plans:
  - id: straighten_and_fold
    steps:
      - { id: pull_flat, prompt: pull, arms: both, regions: 2, action: pull, side: bottom, optional: true, min_confidence: 0.5 }
      - { id: pick_top, prompt: pick, arms: both, regions: 2, action: grasp, side: top, after: [pull_flat], retries: 1 }
      - { id: place_bottom, prompt: place, arms: both, regions: 2, action: place, side: bottom, continues: pick_top }
      - { id: pick_right, prompt: pick, arms: both, regions: 2, action: grasp, side: right, after: [place_bottom], retries: 1 }
      - { id: place_left, prompt: place, arms: both, regions: 2, action: place, side: left, continues: pick_right }
    goal:
      description: Folded in quarters.
      ideal:
        - { line: horizontal_centre, moving: top }
        - { line: vertical_centre, moving: right }
      success: { coverage_max: 0.4, iou_min: 0.5, layers_median_min: 3, area_change_max: 0.05 }
  - id: clip_up
    description: Hang the curtain by clipping its top edge.
    steps:
      - { id: grasp_top, prompt: pick, arms: both, regions: 2, action: grasp, side: top }
      - { id: clip_top, prompt: clip, arms: both, regions: 2, action: clip, continues: grasp_top }
    goal:
      description: Hung over the rail by its top edge.
      success: { lifted_min: 0.5 }
