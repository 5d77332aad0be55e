"""Fine-tune a behaviour-cloned policy from the task's reward: a residual actor-critic on the frozen VLA.

    python scripts/finetune.py env=StackCube init=runs/bc/StackCube-stc_src-seed0
    python scripts/finetune.py env=StackCube init=... finetune.env_steps=100000 finetune.alpha=0.25
    python scripts/finetune.py env=PickCube +experiment=smoke          # the BC smoke run first, then a short fine-tune

The frozen policy runs inside the env (crl.finetune.env.FrozenBasePolicy): at each re-plan it writes its
chunk and features, and the residual actor's action r in [-1, 1]^A becomes base + alpha * r (of the action
range's half-width) at every step. The residual learns with TorchRL's SACLoss (critic ensemble with
LayerNorm, reading the simulator's state; n-step returns; critic warm-up) from rows of features, not frames,
collected by TorchRL collectors over finetune.collectors simulator processes. Rerunning the same
checkpoint_dir resumes from its last checkpoint with its replay buffer. Ends with eval.episodes held-out
episodes of the deterministic residual; writes results.json, history.csv and finetune_curve.png.
"""

import time
from pathlib import Path

import hydra
from omegaconf import DictConfig

from crl.finetune.job import check_finetune_config, finetune


@hydra.main(config_path="../configs", config_name="finetune", version_base="1.3")
def main(cfg: DictConfig) -> None:
    started = time.perf_counter()
    check_finetune_config(cfg)
    results = finetune(cfg, Path(hydra.utils.to_absolute_path(cfg.checkpoint_dir)), started)
    print(f"[crl.finetune] {cfg.env.id}: success {results['success_rate']:.2f} over {results['episodes']} held-out episodes "
          f"(frozen policy: {results['bc_success_rate']}), {results['env_steps']} env steps, "
          f"wall {results['wall_s']['total'] / 60:.1f} min; checkpoint {results['checkpoint']}")


if __name__ == "__main__":
    main()
