# python scripts/correct.py env=StackCube [init=runs/bc/<run>] [correct.rounds=4] [buffer.capacity=N]
# Every BC setting (env, model, compressor, data, optim, train, eval, logger) is configs/bc.yaml's: the
# demos are the same cache, and without init= the BC run is made first with them.
defaults:
  - bc
  - _self_

init: null              # a BC run directory or policy directory; null: train one first (scripts/bc.py's run, in bc_dir)
bc_dir: runs/bc/${env.id}-${compressor.variant}-seed${seed}
checkpoint_dir: runs/correct/${env.id}-${compressor.variant}-seed${seed}
replay: images          # what the buffer stores and what trains: images (frames; the whole policy) or
                        # tokens (the frozen encoder's compressed visual tokens, on disk; the decoder only)

correct:
  rounds: 4
  frames_per_round: 1000  # env steps collected and labelled by the expert each round (~10 steps/s here);
                         # 0: none, every round trains on the demos alone (the control for continued training)
  steps_per_round: 1000   # training steps on demos + corrections after each collection
  beta: 0.5               # probability that a chunk is the expert's in round 0, x beta_decay per round
  beta_decay: 0.5
  labels: expert          # expert: the expert's chunk for every collected state (DAgger); self: the policy's own executed
                          # chunks from its successful episodes alone (filtered self-imitation, the control; needs beta=0)
  eval_episodes: 20       # held-out episodes after each round, on the validation seeds (from train.eval_seed)
  lr: 1e-4                # constant during correction (after the warm-up)
  warmup_steps: 0         # linear from 10% of lr over round 1's first steps (a fresh optimizer); 0: none
  ema_decay: ${train.ema_decay}  # > 0: each round evaluates and publishes a moving average of the weights
                         # (collection runs the iterate); the BC run's setting unless given
  correction_share: null  # null: each batch uniform over demo and correction rows (a collected row is every env step, a
                          # demo row every data.frame_stride-th, so corrections outweigh demos per episode); a number in
                          # [0, 1]: that share of every batch from the corrections once there are any
  collectors: 1           # simulator processes per round and task (TorchRL MultiSyncCollector when > 1; ~1.2 GB each;
                          # a suite keeps tasks x collectors of them)
  collector: local        # local: the collectors run in this job; distributed: TorchRL's DistributedCollector, one
                          # worker per collector, in its own torch.distributed group (not under torchrun)
  launcher: mp            # distributed workers: mp (processes on this machine) or submitit (SLURM jobs on other nodes)
  slurm:                  # launcher=submitit: submitit's executor parameters, over TorchRL's defaults
    timeout_min: 240      # (partition "train", 32 CPUs, 10 minutes: shorter than a correction run)
buffer:
  capacity: 100000        # rows kept, demos included (the demos are never evicted; the oldest corrections are)

hydra:
  run:
    dir: ${checkpoint_dir}/hydra
