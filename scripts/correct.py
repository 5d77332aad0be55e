"""Closed-loop correction (DAgger) of a behaviour-cloned policy, through a TorchRL collector.

    python scripts/correct.py env=StackCube [init=runs/bc/<run>] [correct.rounds=4] [buffer.capacity=N]
    python scripts/correct.py env=ColorSuite init=runs/bc/<suite run>   # a suite: every task's share of each round
    torchrun --nproc_per_node=2 scripts/correct.py env=StackCube      # every rank collects its share, trains data-parallel

Without init= it first runs the BC defaults (scripts/bc.py's run, in bc_dir). On a suite (``env.tasks``:
some of its tasks) each round's frames are split over the tasks as evenly as the collectors allow, one
collector each, their episodes taking the training phrasings in turn; rounds evaluate correct.eval_episodes
over all the tasks (rounded up to a multiple of their number), the final evaluation eval.episodes per task
and phrasing set, as scripts/bc.py's does. Each round collects with the policy beta-mixed with the
privileged expert, labels every visited state with the expert's chunk, trains on demos + labels,
evaluates on the validation seeds (from train.eval_seed; the final evaluation's from eval.seed never
share an episode with them), and checkpoints (policy,
optimizer, buffer, round) atomically: rerunning resumes after the last completed round. Ends with
eval.episodes held-out episodes; writes results.json, rounds.csv and correction_curve.png. Under
torchrun, rank 0 alone evaluates, logs and checkpoints (see crl.correction).
"""

import time
from pathlib import Path

import hydra
from omegaconf import DictConfig

from crl.correction import CorrectionConfig
from crl.distributed import Distributed
from crl.pipeline import check_correct_config, correct, print_results, train_config


@hydra.main(config_path="../configs", config_name="correct", version_base="1.3")
def main(cfg: DictConfig) -> None:
    started = time.perf_counter()
    run_dir = Path(hydra.utils.to_absolute_path(cfg.checkpoint_dir))
    check_correct_config(cfg)  # before the BC stage or any collection (the Hydra callback ran it before Hydra wrote anything)
    correct_cfg, train_cfg = CorrectionConfig.from_config(cfg), train_config(cfg)
    dist = Distributed.from_environment(cfg.device)  # one process, or this rank of a torchrun job
    try:
        results = correct(cfg, run_dir, correct_cfg, train_cfg, dist, started)
    finally:
        dist.close()
    if results is not None:  # rank 0 reports; the other ranks collected their shares and trained
        print_results(results)


if __name__ == "__main__":
    main()
