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
# scripts/finetune.py at smoke size (100 env steps, 50 updates; the other scripts carry and ignore it)
finetune:
  env_steps: 100
  frames_per_batch: 20
  utd: 0.5
  learning_starts: 20
  critic_warmup: 10
  demo_episodes: 0
  batch_size: 16
  hidden: 32
  collectors: 1
  eval_every: 50
  eval_episodes: 1
  checkpoint_every: 25
  log_every: 5
  ppo:                    # finetune.algo=ppo at smoke size: two collections of 8 decisions
    decisions_per_batch: 8
    minibatch: 4
    epochs: 1
