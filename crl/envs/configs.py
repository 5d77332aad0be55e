"""Hydra's ``env`` config group, from the task registry: ``env=<Name>`` for every task and suite.

Each option is ``configs/env/task.yaml`` (the fields every env config has, documented there) with
``id: <Name>``; what differs between tasks lives in :data:`crl.envs.tasks.TASKS`, so adding a task adds
no YAML. A task that needs other fields can have its own ``configs/env/<Name>.yaml``, which is used
instead. Registered in Hydra's ``ConfigStore`` when :mod:`crl.envs` is imported, before any entry point
composes its config.
"""

from __future__ import annotations

from pathlib import Path

from crl.envs.tasks import SUITES, TASKS

__all__ = ["register_env_configs", "ENV_CONFIG_DIR"]

ENV_CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs" / "env"


def register_env_configs(config_dir: Path = ENV_CONFIG_DIR) -> list[str]:
    """Store ``env/<Name>`` for every task and suite without a YAML file of its own; returns the names
    stored. Nothing is stored where ``config_dir`` lacks ``task.yaml`` (crl installed without its configs)."""
    base = config_dir / "task.yaml"
    if not base.is_file():
        return []
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    fields = OmegaConf.load(base)
    store, names = ConfigStore.instance(), []
    for name in [*TASKS, *SUITES]:
        if not (config_dir / f"{name}.yaml").is_file():
            store.store(group="env", name=name, node=OmegaConf.merge(fields, {"id": name}))
            names.append(name)
    return names
