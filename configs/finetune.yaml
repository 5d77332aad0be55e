# python scripts/finetune.py env=StackCube init=runs/bc/<run> [finetune.env_steps=N] [finetune.alpha=0.25]
# A residual actor-critic (SAC) on top of the frozen BC policy: see crl/finetune. Every BC setting (env, model,
# data, eval, logger) is configs/bc.yaml's; without init= the BC run is made first (scripts/bc.py's, in bc_dir).
defaults:
  - bc
  - _self_

init: null              # a BC or corrected run directory, or a policy directory; null: train one first (in bc_dir)
bc_dir: runs/bc/${env.id}-${compressor.variant}-seed${seed}
checkpoint_dir: runs/finetune/${env.id}-seed${seed}

finetune:
  algo: sac               # sac: the residual (TorchRL's SACLoss over a LayerNorm critic ensemble); ppo: chunk-level
                          # PPO on the VLA itself (ClipPPOLoss + GAE over chunk decisions; for many envs: crl/finetune/ppo.py)
  alpha: 0.25             # the residual's bound: a fraction of each action dimension's half-range
  reward: sparse          # sparse: -1 per step until success, terminating there; dense: ManiSkill's normalized_dense - 1
  critic_state: all       # simulator entries the critic reads (asymmetric): all, [] or actor / articulation names
  env_steps: 80000        # env steps collected by the residual (the expert's demo episodes aside); 16,000 took 39 min here
                          # with evaluations (benchmarks/results/finetune-StackCube-2026-12-25.json)
  frames_per_batch: 200   # env steps per collection, over all collectors
  utd: 1                  # updates per env step (an update took ~70 ms here with the loop's overheads: the JSON above)
  learning_starts: 2000   # env steps collected before the first update
  critic_warmup: 2000     # updates of the critics alone before the actor and temperature move
  bc_weight: 1.0          # > 0: TD3+BC's anchor on the actor: its residual pulled towards each row's own (the behaviour's
                          # on online rows, the expert's on demo rows), its SAC term normalised by its mean |value| ...
  q_weight: 2.5           # ... times this (TD3+BC's alpha)
  batch_size: 256
  lr: 3e-4
  gamma: 0.97
  n_step: 3               # n-step returns (TorchRL's MultiStep)
  tau: 0.005              # target critics' soft-update rate
  capacity: 200000        # online rows kept (features, not frames: ~1.5 KB each)
  demo_episodes: 40       # episodes of the expert acting through the residual env (its action clipped to the bound);
                          # 40 on StackCube: all solved, 1,785 rows, ~7 min here
  demo_share: 0.5         # the share of every batch from those rows, where there are any
  demo_cache: true        # keep those rows in data.dir/residual_demos/<task>-<n>ep-<hash of the policy and settings>
                          # and load them in the next run of the same settings (seconds, not minutes)
  hidden: 256
  layers: 2
  critics: 2
  init_std: 0.05          # the residual's pre-tanh standard deviation at step 0 (its mean starts at 0: the BC policy). The
                          # collection's success on StackCube at 0.5 / 0.2 / 0.1 / 0.05 / 0.01: 20 / 51 / 65 / 78 / 79%
                          # (python benchmarks/residual_exploration.py: benchmarks/results/residual_exploration-StackCube.json)
  learn_std: false        # false: the exploration stays init_std (the actor learns its mean alone); true: SAC's learnt
                          # scale, which grew 0.05 -> 1.2 in 500 updates on StackCube and collapsed the collection
                          # (docs/experiments/2026-12-25-residual-finetune.md)
  entropy_init: 0.001     # SAC's temperature at the start (0.05 drove the learnt scale up); fixed there while learn_std
                          # is false (a fixed scale cannot reach SAC's entropy target: a learnt one grew 0.001 -> 0.037)
  collectors: 2           # simulator processes collecting (TorchRL MultiSyncCollector when > 1)
  eval_every: 20000       # updates between evaluations on the validation seeds (from train.eval_seed); 20 episodes
                          # take ~2 min here (one process, beside idle collectors), and one at step 0 measures the frozen policy
  eval_episodes: 20
  checkpoint_every: 2500  # updates; each checkpoint holds the replay buffer: a killed run resumes with it
  log_every: 50
  seed: ${seed}
  ppo:                    # algo=ppo only (lr, gamma, env_steps, critic_state above apply too)
    train: head           # head: the L1 head and the log-std; decoder: LLM, proprio projector, queries, head (LoRA where pretrained)
    epochs: 4
    minibatch: 64         # decisions per update
    decisions_per_batch: 128  # chunk decisions per collection
    clip: 0.2
    gae_lambda: 0.95
    entropy_coef: 0.0
    init_std: 0.3         # the chunk Gaussian's standard deviation at step 0 (normalised action units)
    value_hidden: 256

hydra:
  run:
    dir: ${checkpoint_dir}/hydra
