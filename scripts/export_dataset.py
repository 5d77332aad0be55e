"""Write a crl demo cache as a LeRobot dataset (the v3.0 format lerobot 0.4 writes; docs/datasets.md).

    python scripts/export_dataset.py cache=data/PickCube-400demos-64px-s4-<hash> out=exports/pickcube
    python scripts/export_dataset.py cache=... out=... fps=5     # relabel the timestamps (default: 20 Hz / frame stride)

One row per cached frame: its camera images (PNG in the parquet), the full observed state (each column named
<entry>/<i>), the action executed at that frame and, above stride 1, every step's action up to the next frame
(``crl.step_actions``), so ``bc.py data.source=lerobot data.path=<out>`` trains on exactly the cache's rows.
"""

from pathlib import Path

import hydra
from omegaconf import DictConfig

from crl.data.lerobot import export_lerobot
from crl.data.lerobot_format import read_info


@hydra.main(config_path="../configs", config_name="export_dataset", version_base="1.3")
def main(cfg: DictConfig) -> None:
    try:
        out = export_lerobot(hydra.utils.to_absolute_path(cfg.cache), hydra.utils.to_absolute_path(cfg.out), fps=cfg.fps,
                             robot_type=cfg.robot_type)
    except (OSError, ValueError) as error:  # a bad cache= or out=, named
        raise SystemExit(f"Error: {error}") from None
    info = read_info(out)
    print(f"LeRobot dataset ({info['codebase_version']}): {info['total_episodes']} episodes, {info['total_frames']} frames "
          f"at {info['fps']} fps, features {[k for k in info['features']]}")
    print(f"written to {Path(out)}")


if __name__ == "__main__":
    main()
