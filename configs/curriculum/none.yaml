# Behaviour cloning's demo curriculum (crl.training.config.CurriculumConfig): what the demo buffer draws and how rows
# are rewritten over a run. These defaults change nothing; the colour suite's recipe is configs/experiment/colorpick.yaml.
first_steps_share: 0.0 # > 0: this share of each batch (in expectation) from the rows of each demo's first
                       # curriculum.first_steps steps, where only the instruction says which cube to go to (the colour
                       # suite); 0: every row equally likely
first_steps: 4         # with frames every 4 steps (data.frame_stride): each demo's first frame
first_steps_until: null # N: the first_steps_share oversampling for steps < N only, first_steps_after from N
                       # (e.g. once the colour words are learnt, the rest of the demos' steps get the batches); instruction:
                       # until the policy uses the words (the mean instruction_effect of the last 5 log rows reaches
                       # curriculum.instruction_check_min; logged as first_steps_share); null: throughout
first_steps_after: 0.0 # the first-steps share from first_steps_until on; 0: every row equally likely
recolour_share: 0.0    # the colour suite: this share of rows drawn with the four cubes' colours permuted, frames and
                       # instruction words together (crl/data/recolour.py: 24 colourings of each demo's layout); 0: none
recolour_from: 0       # the first step whose rows are recoloured: the scenes as rendered before it; 0: from the start.
synonym_share: 0.0     # the colour suite: this share of rows with each colour word replaced by a training synonym
                       # (crl/envs/tasks.py COLOR_TRAIN_SYNONYMS: scarlet, lime, navy, amber, ...; never a held-out word),
                       # from curriculum.recolour_from on, after the recolouring; 0: the demos' own words
word_dropout: 0.0      # the colour suite: each word of a row's instruction but the colour words dropped with this chance
                       # (crl.data.instructions.WordDropout), from curriculum.recolour_from on, after the synonyms; 0: none
instruction_check_at: null  # N: at step N warn if instruction_effect (logged where rows hold several instructions) is
instruction_check_min: 0.05 # still below this (the last 5 log rows' mean): the policy ignores the words
