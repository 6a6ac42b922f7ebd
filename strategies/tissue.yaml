# Tissue: pulled out of its box by the exposed sheet, drawn until its trailing edge has passed
# where it was taken (wholly off the box), then let go over the table beside the box. A place
# grounded on the sheet would put it back onto the box, where it still lies in the image.
category: tissue
description: Pull a sheet out of the box and let it down on the table.
min_confidence: 0.3
plans:
  - id: pull_out_and_place
    steps:
      - { id: pull_sheet, prompt: pull_out, arms: either, regions: 1, action: pull, retries: 2 }
      # Held up out of its box, the sheet's outline fits the flat template less well.
      - { id: place_sheet, prompt: place, arms: either, regions: 1, action: release, continues: pull_sheet, min_confidence: 0.15 }
    goal:
      description: A sheet pulled out of its box and laid on the table.
      success: { off_box_min: 0.8, moved_min: 0.05 }
