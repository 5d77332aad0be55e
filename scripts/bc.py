"""Behaviour cloning end to end: demos -> Compressor-VLA policy -> closed-loop success rate.

    python scripts/bc.py env=PickCube [compressor=none] [seed=1] [data.source=expert] [checkpoint_dir=DIR] [+experiment=smoke]
    python scripts/bc.py device=cuda train.precision=bf16 ...         # a GPU; device=auto takes one where there is one
    torchrun --nproc_per_node=2 scripts/bc.py ...                      # data parallel (gloo on CPU, NCCL on GPUs)

Generates (or reuses) the demo cache, trains with AdamW on the paper's schedule shape, evaluates
in closed loop every train.eval_every steps on seeds the demos did not use, logs to wandb
(offline) and CSV, draws the training curve, checkpoints atomically, resumes from the last
checkpoint of checkpoint_dir, and ends with the success rate over eval.episodes episodes.
"""

from pathlib import Path

import hydra
from omegaconf import DictConfig

from crl.distributed import Distributed
from crl.pipeline import behaviour_cloning, check_config, print_results


@hydra.main(config_path="../configs", config_name="bc", version_base="1.3")
def main(cfg: DictConfig) -> None:
    check_config(cfg, script="bc.py")  # before any demo is planned or model built
    run_dir = Path(hydra.utils.to_absolute_path(cfg.checkpoint_dir))
    dist = Distributed.from_environment(cfg.device)  # one process, or this rank of a torchrun job
    try:
        results = behaviour_cloning(cfg, run_dir, dist)
    finally:
        dist.close()
    if results is None:  # a rank other than 0: it trained; rank 0 evaluates and reports
        return
    print_results(results)

if __name__ == "__main__":
    main()
