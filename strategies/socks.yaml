# A pair of socks: the right sock is laid onto the left one, then the pair is rolled up
# from the toes.
category: socks
description: Right sock onto the left, then roll the pair.
min_confidence: 0.3
plans:
  - id: pair_and_roll
    steps:
      - { id: pick_right_sock, prompt: pick, arms: either, regions: 1, action: grasp, side: right, retries: 1 }
      - { id: place_on_left_sock, prompt: place, arms: either, regions: 1, action: place, side: left, continues: pick_right_sock }
      - { id: roll_pair, prompt: roll, arms: either, regions: 1, action: roll, after: [place_on_left_sock] }
    goal:
      description: The right sock on the left one, then rolled (folded over) together.
      ideal:
        - { line: vertical_centre, moving: right }
      success: { coverage_max: 0.45, iou_min: 0.5, layers_median_min: 2, area_change_max: 0.05 }
