# Tissue: pulled out of its box by the exposed sheet and placed flat.
category: tissue
description: Pull a sheet out of the box and place it.
min_confidence: 0.3
plans:
  - id: pull_out_and_place
    steps:
      - { id: pull_sheet, prompt: pull_out, arms: either, regions: 1, action: pull, retries: 2 }
      # Held up out of its box, the sheet's outline fits the flat template less well.
      - { id: place_sheet, prompt: place, arms: either, regions: 1, action: place, continues: pull_sheet, min_confidence: 0.15 }
    goal:
      description: A sheet pulled out of its box and laid on the table.
      success: { off_box_min: 0.8, moved_min: 0.05 }
