# @package _global_
# The colour suite's four pick tasks (one policy, four instructions, only the words say which cube) with the recipe
# measured in docs/experiments/2026-12-25-instruction-suite-record.md ("Language that generalises"; its three seeds:
# benchmarks/results/ablation-colorpick-128px-mpnet-dropout-qnorm-schedule.{json,md}): 128 px, 600 scenes (2,400 demos),
# MPNet instruction features (make text-mpnet), the colours permuted from step 2,000, word dropout, LayerNorm on the compressor's queries
# and the demos' first frames at 90% of each batch until the policy uses the words, 50% after (the first share takes
# training seeds off the plateau where the words are never used; held throughout, one seed never learnt to read the
# goal). `python scripts/bc.py +experiment=colorpick`: ~30-45 min of training and ~3-4 min of evaluation on 2 cores once
# the demo caches exist (~16 min to build them the first time).
defaults:
  - override /env: ColorSuite

checkpoint_dir: runs/bc/colorpick-${compressor.variant}-seed${seed}
env:
  tasks: [PickRedCube, PickGreenCube, PickBlueCube, PickYellowCube]
data:
  num_demos: 2400          # 600 per task: one layout per seed under all four instructions
model:
  vision:
    image_size: 128        # 256 patches: compressor.w=4 gives 16 windows (32 tokens with STC's 16)
  text_encoder:
    pretrained: all-mpnet-base-v2
compressor:
  w: 4
  query_norm: true
train:
  steps: 6000
  random_shift: 8
  eval_episodes: 0         # no in-training evaluation, as in the measured runs (the final one below)
curriculum:
  first_steps_share: 0.9
  first_steps_until: instruction  # the five-row mean instruction_effect at instruction_check_min (0.05): then
  first_steps_after: 0.5          # this share (the measured runs switched at step 1,250-1,450)
  recolour_share: 1.0
  recolour_from: 2000
  word_dropout: 0.3
  instruction_check_at: 2000  # a warning if the policy still ignores the words by then (the plateau)
eval:
  episodes: 25             # per task and phrasing set: 100 episodes per set
  instructions: [train, heldout]
