# Short-sleeved T-shirt, laid flat front down. Sleeves are folded onto the body, then the
# shirt is folded in half from the shoulders down onto the hem.
category: short_T-shirt
description: Sleeves to the centre, then shoulders onto the hem.
min_confidence: 0.3
plans:
  - id: sleeves_then_half
    steps:
      - id: grasp_sleeves
        prompt: grasp_sleeve
        arms: both
        regions: 2
        action: grasp
        retries: 1
        description: Both arms take one sleeve each.
      - id: sleeves_to_center
        prompt: put_center
        arms: both
        regions: 2
        action: place
        continues: grasp_sleeves
        description: Lay both sleeves over the middle of the body.
      # With its sleeves folded in, the shirt's outline fits the flat template less well:
      # the steps after the first fold accept a lower fit confidence.
      - id: grasp_shoulders
        prompt: grasp_shoulder
        arms: both
        regions: 2
        action: grasp
        after: [sleeves_to_center]
        # The sleeves laid on the body heap up beside the shoulders: a fingertip landing on
        # the heap stops the descent above the cloth between the fingers. The second try
        # turns the hand a quarter turn, the third also comes down further in, off the heap.
        retries: 2
        min_confidence: 0.15
      - id: shoulders_to_hem
        prompt: put_hem
        arms: both
        regions: 2
        action: place
        continues: grasp_shoulders
        min_confidence: 0.15
        description: Fold the top half down onto the hem.
goal:
  description: Sleeves on the body, then folded in half from the shoulders onto the hem.
  ideal:
    - { line: right_side, moving: outside }
    - { line: left_side, moving: outside }
    - { line: horizontal_centre, moving: top }
  success: { coverage_max: 0.55, iou_min: 0.55, layers_median_min: 2, area_change_max: 0.05 }
