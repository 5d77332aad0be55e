"""Closed-loop evaluation of a served policy: rollout_eval.py's episodes, each action from scripts/serve.py.

    python scripts/serve.py checkpoint=runs/bc/<run> &
    python scripts/remote_eval.py host=127.0.0.1 port=8765 env=PickCube episodes=100 seed=1000000 output=results.json

Builds the env from the server's metadata as crl.evaluation.evaluate builds it from the policy (image size,
cameras, the camera views and proprio entries the checkpoint carries), so the same checkpoint and seeds give
the same episodes as ``rollout_eval.py``. Prints a table and writes JSON: success_rate (success at any step),
success_at_end, subgoal_rates, episodes, mean_episode_length, request_latency_ms (round trip), the seeds.
"""

import json
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from crl.envs import get_task
from crl.envs.tasks import is_suite
from crl.evaluation import SUCCESS_REPORTED, format_rates
from crl.io import write_text_atomic
from crl.serving import Client
from crl.serving.remote import remote_evaluate

#: env.* keys the server's metadata decides (or that remote_eval does not read)
FROM_SERVER = ("id", "tasks", "num_envs", "image_size", "cameras", "ignore_terminations")


@hydra.main(config_path="../configs", config_name="remote_eval", version_base="1.3")
def main(cfg: DictConfig) -> None:
    if is_suite(cfg.env.id):
        raise ValueError(f"env={cfg.env.id} is a suite; remote_eval.py evaluates one task (a suite, per task and phrasing: rollout_eval.py)")
    task = get_task(cfg.env.id)  # an unknown env, naming the known ones
    if cfg.env.num_envs != 1:
        raise ValueError(f"env.num_envs={cfg.env.num_envs}; expected 1: remote_eval.py drives one env over one connection")
    if cfg.env.get("instruction") is None and len(task.instructions) > 1:
        raise ValueError(f"{cfg.env.id} has {len(task.instructions)} phrasings, which rollout_eval.py evaluates in blocks; "
                         "give one with env.instruction=...")
    if cfg.episodes < 1:
        raise ValueError(f"episodes={cfg.episodes} must be >= 1")
    env_kwargs = {k: v for k, v in OmegaConf.to_container(cfg.env, resolve=True).items() if k not in FROM_SERVER and v is not None}
    with Client(cfg.host, cfg.port, token=cfg.token) as client:
        meta = client.metadata
        if meta["task"] not in (None, cfg.env.id):
            print(f"[remote_eval] warning: the server's policy was trained on {meta['task']}; evaluating it on {cfg.env.id}")
        result = remote_evaluate(client, cfg.env.id, episodes=cfg.episodes, seed=cfg.seed, stop_on_success=not cfg.full_episodes,
                                 env_kwargs=env_kwargs)
    report = {
        "server": f"ws://{cfg.host}:{cfg.port}", "task": cfg.env.id, "served_task": meta["task"],
        "instruction": cfg.env.get("instruction") or task.instruction,
        "success_rate": result["success_rate"], "success_at_end": result["success_at_end"] if cfg.full_episodes else None,
        "success": SUCCESS_REPORTED, "subgoal_rates": result["subgoal_rates"],
        "episodes": result["episodes"], "mean_episode_length": result["mean_episode_length"],
        "request_latency_ms": result["request_latency_ms"], "replan_interval": meta["action"]["replan_interval"],
        "policy": meta["policy"], "seeds": result["seeds"], "success_per_episode": result["success_per_episode"],
    }
    output = Path(hydra.utils.to_absolute_path(cfg.output))
    output.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(output, json.dumps(report, indent=2))
    width = max(len(k) for k in report)
    for key in ("server", "task", "success_rate", "success_at_end", "episodes", "mean_episode_length", "replan_interval"):
        value = report[key]
        print(f"{key:>{width}}  {value:.4g}" if isinstance(value, float) else f"{key:>{width}}  {value}")
    latency = report["request_latency_ms"]
    print(f"{'request ms':>{width}}  median {latency['median']:.3g}, p99 {latency['p99']:.3g} over {latency['requests']}")
    print(f"{'seeds':>{width}}  {report['seeds'][0]}..{report['seeds'][-1]}")
    print(f"{'subgoals':>{width}}  {format_rates(report['subgoal_rates'])}")
    print(f"wrote {output}")


if __name__ == "__main__":
    main()
