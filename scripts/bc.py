"""Behaviour cloning end to end: demos -> Compressor-VLA policy -> closed-loop success rate.

    python scripts/bc.py env=PickCube [compressor=none] [seed=1] [data.source=expert] [checkpoint_dir=DIR] [+experiment=smoke]

Generates (or reuses) the demo cache, trains with AdamW on the paper's schedule shape, evaluates
in closed loop every train.eval_every steps on seeds the demos did not use, logs to wandb
(offline) and CSV, draws the training curve, checkpoints atomically, resumes from the last
checkpoint of checkpoint_dir, and ends with the success rate over eval.episodes episodes.
"""

from pathlib import Path

import hydra
from omegaconf import DictConfig

from crl.evaluation import format_rates
from crl.pipeline import behaviour_cloning, check_config


@hydra.main(config_path="../configs", config_name="bc", version_base="1.3")
def main(cfg: DictConfig) -> None:
    check_config(cfg, script="bc.py")  # before any demo is planned or model built
    run_dir = Path(hydra.utils.to_absolute_path(cfg.checkpoint_dir))
    results = behaviour_cloning(cfg, run_dir)
    first, last = results["eval_seeds"]
    print(f"success rate {results['success_rate']:.1%} over {results['episodes']} episodes (seeds {first}..{last})")
    print(f"episodes reaching each subgoal: {format_rates(results['subgoal_rates'])}")
    print(f"checkpoint: {results['checkpoint']}")


if __name__ == "__main__":
    main()
