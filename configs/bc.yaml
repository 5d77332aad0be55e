# python scripts/bc.py env=PickCube [compressor=none] [seed=1] [checkpoint_dir=DIR] [+experiment=smoke]
defaults:
  - env: PickCube
  - model: cpu
  - compressor: stc_src
  - curriculum: none
  - _self_

seed: 0
device: auto             # cpu, cuda, cuda:N, or auto (the GPU where there is one); simulators always run on the CPU
# one directory per run: re-running with the same one resumes from its last checkpoint
checkpoint_dir: runs/bc/${env.id}-${compressor.variant}-seed${seed}

env:
  image_size: ${model.vision.image_size}  # the env renders what the vision tower reads

data:
  num_demos: null        # null: the task's own (crl/envs/tasks.py: 400; a suite: each task's); N: N (a suite: split evenly)
                         # data costs ~2.0 s per planned demo here (plan + convert + render); see docs/experiments/2026-12-25-behaviour-cloning-record.md
  frame_stride: 4        # render every 4th demo step: frames are the cost of RGB demos on a CPU
  source: null           # planner: ManiSkill's motion planner + conversion; expert: crl's scripted expert (crl/experts);
                         # null: the task's (crl/envs/tasks.py: expert for PickCube, where it was measured better);
                         # lerobot: read the LeRobot dataset (v3.0) in data.path instead (docs/datasets.md);
                         # rlds: read the RLDS / Open X-Embodiment dataset (a TFDS directory) in data.path instead
  demo_path: null        # your own ManiSkill .h5 trajectories (with env states) instead of planning
  path: null             # data.source=lerobot: the LeRobot dataset directory (meta/info.json, data/chunk-000/file-000.parquet, ...);
                         # data.source=rlds: the TFDS version directory (dataset_info.json, features.json, <name>-train.tfrecord-*)
  lerobot:               # data.source=lerobot: the dataset's feature for each of crl's (docs/datasets.md)
    state: observation.state
    action: action
    cameras: {}          # {camera: feature}, e.g. {base_camera: observation.images.front}; a camera not named: observation.images.<camera>
  rlds:                  # data.source=rlds: the dataset's step feature for each of crl's, as a step's paths (docs/datasets.md)
    state: [observation/state]  # concatenated in order, each an entry named by its last part (observation/qpos: qpos),
                                # which selects the policy's proprio: e.g. [observation/qpos, observation/tcp_pose, observation/goal_pos]
    action: action
    instruction: language_instruction  # null: every step gets the task's instruction
    cameras:             # {camera: feature}; a camera not named reads observation/<camera>
      base_camera: observation/image  # Open X-Embodiment's main camera; another: +data.rlds.cameras.hand_camera=observation/wrist_image
    split: train         # the TFDS split read
  expert_noise: 0.0      # data.source=expert: std of noise executed on the arms, the expert's own action recorded (DART)
  expert_detour: 0       # data.source=expert, colour suite: the first 0..N steps (from the seed) reach toward a cube the
                         # instruction does not name, the expert's action recorded; then the expert acts (only the instruction says where to)
  dir: data              # the demo cache
  num_procs: 2

optim:
  lr: 5e-4
  weight_decay: 0.01
  batch_size: 64
  grad_clip: 1.0
  backbone_lr: null      # the pretrained vision tower's and LLM's rate (LoRA adapters); null: optim.lr
  fused: true            # fused AdamW where this torch has it (a warning and the per-tensor loop where not)

train:
  steps: null            # null: the task's (crl/envs/tasks.py TaskSpec.train_steps: 6000, StackCube and TwoRobotStackCube 10000)
  warmup_steps: 500
  decay_at: 0.667
  decay_factor: 0.1
  random_shift: 4
  log_every: 50
  eval_every: 2000
  eval_episodes: 10
  eval_seed: 2000000     # the in-training evaluations' seeds from here: a validation block, disjoint from the demos'
                         # (0 up) and the final evaluation's (eval.seed up), so curve and reported figure share no episode
  checkpoint_every: 500
  keep_every: null       # N: also keep the policy of every N-th step in <checkpoint_dir>/steps/step-<N>/ (to measure a run along its way)
  replan_interval: null  # null: the task's (TaskSpec.replan_interval): whole chunks (8 of 8 beat 4 of 8 on PickCube), 4 on TwoRobotStackCube
  precision: fp32        # or bf16: autocast (the 7B config on a GPU); weights and optimizer state stay fp32
  ema_decay: 0.0         # > 0 (e.g. 0.999): evaluate and publish a moving average of the weights (trainer.pt keeps the iterate); 0: the last iterate
  strategy: ddp          # under torchrun: ddp (each process holds the policy) or fsdp (sharded: a backbone too big for one device)
  checkpoint_format: full  # under fsdp: full (weights and optimizer gathered to rank 0) or sharded (each process writes its shards, DCP)

eval:
  episodes: 100
  seed: 1000000          # demos use seeds from 0 up
  full_episodes: false   # true: run every episode to its limit (adds success_at_end); false: stop at success
  num_envs: 2            # simulator processes for evaluation (one per core), also used by train.eval_every
  instructions: null     # phrasing sets evaluated: [train], [heldout] (paraphrases never trained on) or both;
                         # null: train, and heldout where the tasks have held-out phrasings (env=ColorSuite)

logger:
  backend: wandb         # wandb (offline) + csv, or csv
  project: crl

hydra:
  run:
    dir: ${checkpoint_dir}/hydra
  callbacks:
    check_run_directory:  # checkpoint_dir refused clearly before Hydra makes its run directory inside it
      _target_: crl.pipeline.CheckRunDirectory
