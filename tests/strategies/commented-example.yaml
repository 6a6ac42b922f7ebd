# A commented example of the strategy format (schema: schemas/strategy.schema.json).
# One file per object category; the file name is the category.
category: towel                 # AGDDO15 category this strategy organizes
description: Fold right onto left, then top onto bottom.
min_confidence: 0.3             # default for steps that set none; below it: retry/skip/next plan
plans:                          # alternatives, tried by ascending preference
  - id: quarter_fold
    preference: 0               # optional; defaults to the position in the file
    steps:
      - id: pick_right          # unique in the whole file
        prompt: pick            # verb_noun prompt from the plugin's vocabulary
        arms: both              # left | right | both | either
        regions: 2              # contact regions: both arms need 2, a single arm takes 1
        action: grasp           # grasp | place | release | pull | hang | roll | clip
        side: right             # where the regions lie: pick on the right, place on the left
        retries: 1              # re-ground on a new frame once before giving up
      - id: place_left
        prompt: place
        arms: both
        regions: 2
        action: place
        side: left
        continues: pick_right   # carries on the held cloth: implies `after`, same arms
      - id: pick_top
        prompt: pick
        arms: both
        regions: 2
        action: grasp
        side: top
        after: [place_left]     # order dependencies inside the plan
      - id: place_bottom
        prompt: place
        arms: both
        regions: 2
        action: place
        side: bottom
        continues: pick_top
        min_confidence: 0.4     # overrides the file default
  - id: one_arm
    description: A fallback with a single arm, taken when the first plan cannot be grounded.
    steps:
      - { id: pick_corner, prompt: pick, arms: either, regions: 1, action: grasp }
      - { id: place_corner, prompt: place, arms: either, regions: 1, action: place, continues: pick_corner }
      - { id: smooth, prompt: pull, arms: either, regions: 1, action: pull, after: [place_corner], optional: true }
