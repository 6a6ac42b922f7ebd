# A pair of socks: the right sock is carried by both arms, at its cuff and its heel, and laid
# onto the left one, then the pair is rolled up from the toes.
category: socks
description: Right sock onto the left, then roll the pair.
min_confidence: 0.3
plans:
  - id: pair_and_roll
    steps:
      - { id: pick_right_sock, prompt: pick, arms: both, regions: 2, action: grasp, side: right, retries: 1 }
      - { id: place_on_left_sock, prompt: place, arms: both, regions: 2, action: place, side: left, continues: pick_right_sock }
      - { id: roll_pair, prompt: roll, arms: either, regions: 1, action: roll, after: [place_on_left_sock] }
    goal:
      description: The right sock on the left one, then rolled (folded over) together.
      ideal:
        # Carried, not turned over: the right sock lies on the left one as the left one lies.
        - { line: vertical_centre, moving: right, carry: true }
      success: { coverage_max: 0.45, iou_min: 0.5, layers_median_min: 2, area_change_max: 0.05 }
