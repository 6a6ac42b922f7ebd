# Necktie: rolled up from the narrow end; fallback hung by its middle.
category: tie
description: Roll from the tip; fallback hang.
min_confidence: 0.3
plans:
  - id: roll
    steps:
      - { id: roll_tie, prompt: roll, arms: either, regions: 1, action: roll, retries: 1 }
  - id: hang
    steps:
      - { id: pick_tie, prompt: pick, arms: either, regions: 1, action: grasp }
      - { id: hang_tie, prompt: hang, arms: either, regions: 1, action: hang, continues: pick_tie }
