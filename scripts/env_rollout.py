"""Roll out random actions in a crl env and report what it returns.

    python scripts/env_rollout.py env=PickCube episodes=2 seed=0 [env.num_envs=2] [env.image_size=64]

A check that the simulator, the renderer and the TorchRL wrapper work on this machine; the
first thing ``make bc`` runs until behaviour cloning lands.
"""

import json
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from crl import keys
from crl.envs import env_from_config


@hydra.main(config_path="../configs", config_name="env_rollout", version_base="1.3")
def main(cfg: DictConfig) -> None:
    start = time.perf_counter()
    env = env_from_config(cfg.env)
    built = time.perf_counter() - start
    env.set_seed(cfg.seed)
    steps, success, start = 0, 0, time.perf_counter()
    for _ in range(cfg.episodes):
        td = env.rollout(10_000, break_when_any_done=True)
        steps += td.numel()
        success += int(td["next", keys.SUCCESS_KEY].reshape(*td.batch_size, -1).any(-1).any(-1).sum())
    elapsed = time.perf_counter() - start
    images = {k: tuple(v.shape[-3:]) for k, v in td["observation", "image"].items()} if "image" in td["observation"].keys() else {}
    report = {
        "task": cfg.env.id,
        "instruction": td.reshape(-1)[0][keys.INSTRUCTION_KEY],
        "episodes": cfg.episodes * env.batch_size.numel(),
        "steps": steps,
        "steps_per_s": steps / elapsed,
        "build_s": built,
        "images": images,
        "state_dim": td[keys.STATE_KEY].shape[-1],
        "action_dim": env.action_spec.shape[-1],
        "random_policy_successes": success,
        "state_finite": bool(torch.isfinite(td[keys.STATE_KEY]).all()),
    }
    env.close()
    for key, value in report.items():
        print(f"{key:>24}: {value}")
    if cfg.output:
        Path(cfg.output).write_text(json.dumps(report, indent=2, default=str))


if __name__ == "__main__":
    main()
