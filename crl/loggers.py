"""Run logging through TorchRL's loggers: wandb (offline by default) with a CSV log beside it."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["RunLogger", "make_logger"]


class RunLogger:
    """Fan ``log_scalar`` out to several TorchRL loggers."""

    def __init__(self, loggers: list):
        self.loggers = loggers

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        for logger in self.loggers:
            logger.log_scalar(name, value, step=step)

    def log_hparams(self, params: dict) -> None:
        for logger in self.loggers:
            logger.log_hparams(params)

    def close(self) -> None:
        """Flush and close every logger (wandb prints its sync hint here, not after a run's last lines)."""
        for logger in self.loggers:
            logger.close()


def make_logger(backend: str, run_dir: str | os.PathLike, exp_name: str, project: str = "crl") -> RunLogger:
    """``backend="wandb"``: wandb offline (set ``WANDB_MODE=online`` to sync) plus CSV; ``"csv"``: CSV only.

    Both write under ``run_dir`` (wandb in ``run_dir/wandb``, CSV in ``run_dir/csv``).
    """
    from torchrl.record.loggers import CSVLogger

    if backend not in ("wandb", "csv"):
        raise ValueError(f"logger.backend={backend!r}; expected 'wandb' or 'csv'")
    run_dir = Path(run_dir)
    loggers = [CSVLogger(exp_name, log_dir=str(run_dir / "csv"))]
    if backend == "wandb":
        from torchrl.record.loggers.wandb import WandbLogger

        offline = os.environ.get("WANDB_MODE", "offline") != "online"
        loggers.append(WandbLogger(exp_name, offline=offline, save_dir=str(run_dir), project=project, log_env_packages=False))
    return RunLogger(loggers)
