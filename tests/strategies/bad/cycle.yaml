category: towel
plans:
  - id: fold
    steps:
      - { id: pick_right, prompt: pick, arms: both, regions: 2, action: grasp, after: [place_bottom] }
      - { id: place_left, prompt: place, arms: both, regions: 2, action: place, continues: pick_right }
      - { id: pick_top, prompt: pick, arms: both, regions: 2, action: grasp, after: [place_left] }
      - { id: place_bottom, prompt: place, arms: both, regions: 2, action: place, continues: pick_top }
