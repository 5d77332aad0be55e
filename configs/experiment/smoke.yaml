# @package _global_
# The same path as the default run, in about two minutes: for tests and first checks.
checkpoint_dir: runs/smoke/${env.id}-${compressor.variant}-seed${seed}
data:
  num_demos: 4
  frame_stride: 8
train:
  steps: 20
  warmup_steps: 5
  log_every: 5
  eval_every: 20
  eval_episodes: 1
  checkpoint_every: 10
optim:
  batch_size: 8
eval:
  num_envs: 1
  episodes: 2
# scripts/correct.py's rounds at smoke size (two short rounds; bc.py carries and ignores them)
correct:
  rounds: 2
  frames_per_round: 40
  steps_per_round: 10
  eval_episodes: 1
