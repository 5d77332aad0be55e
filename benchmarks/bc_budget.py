"""What a `scripts/bc.py` run costs on this machine: seconds per demo and training steps/s.

Builds fresh demo caches of two sizes (ManiSkill's planner, its converter, crl's renderer; the
stage timings come from each cache's ``meta.json``) and fits each stage as start-up + N x per-demo
seconds; times ``--steps`` training steps of each compressor variant at the config's batch size
(after a warm-up); projects the whole default run of configs/bc.yaml: data + training +
evaluations. Prints a table and writes JSON.

    python benchmarks/bc_budget.py [--task PickCube] [--demos 10 50] [--steps 40] [--output outputs/benchmarks/bc_budget.json]

Evaluation is projected at ``--eval-s-per-episode`` (2.8 s: the default PickCube run's final
100 episodes took 4.6 min in two processes).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from crl import keys  # noqa: E402
from crl.data.dataset import META_FILE, DemoDatasetSpec, build_demo_dataset, load_demo_dataset  # noqa: E402
from crl.envs import get_task  # noqa: E402
from crl.io import write_text_atomic  # noqa: E402
from crl.modules.factory import CONFIG_DIR, load_config_group, policy_from_config  # noqa: E402
from crl.training import TrainConfig, behaviour_cloning_trainer  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="PickCube")
    parser.add_argument("--demos", type=int, nargs=2, default=[10, 50], help="the two cache sizes the fit uses")
    parser.add_argument("--steps", type=int, default=40, help="timed training steps per variant (after 5 of warm-up)")
    parser.add_argument("--variants", nargs="+", default=["stc_src", "none"])
    parser.add_argument("--eval-s-per-episode", type=float, default=2.8)
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/bc_budget.json"))
    args = parser.parse_args()
    bc = OmegaConf.load(CONFIG_DIR / "bc.yaml")
    model_cfg = load_config_group("model", "cpu")
    task = get_task(args.task)

    small, large = sorted(args.demos)
    if not 1 <= small < large:
        raise ValueError(f"--demos {args.demos}: expected two different counts >= 1")
    with tempfile.TemporaryDirectory(prefix="crl-bc-budget-") as root:
        timings = {}
        for n in (small, large):
            spec = DemoDatasetSpec(task=args.task, num_demos=n, image_size=model_cfg["vision"]["image_size"],
                                   frame_stride=bc.data.frame_stride)
            cache = build_demo_dataset(spec, Path(root) / str(n), num_procs=bc.data.num_procs)
            timings[n] = {stage.removesuffix("_s"): seconds
                          for stage, seconds in json.loads((cache / META_FILE).read_text())["timings"].items()}
        per_demo = {stage: (timings[large][stage] - timings[small][stage]) / (large - small) for stage in timings[large]}
        startup = {stage: timings[small][stage] - small * per_demo[stage] for stage in timings[small]}
        dataset = load_demo_dataset(cache, chunk_size=model_cfg["chunk_size"], proprio=task.proprio)
        steps_per_s = {}
        for variant in args.variants:
            torch.manual_seed(0)
            policy = policy_from_config(model_cfg, load_config_group("compressor", variant),
                                        action_dim=dataset.data[keys.ACTION_CHUNK_KEY].shape[-1],
                                        proprio_dim=dataset.data[keys.STATE_KEY].shape[-1],
                                        proprio=dataset.meta.get("proprio"))
            trainer = behaviour_cloning_trainer(policy, dataset, TrainConfig(steps=args.steps + 5, batch_size=bc.optim.batch_size),
                                                run_dir=Path(root) / variant, task=args.task)
            for _ in range(5):
                trainer.train_step()
            start = time.perf_counter()
            for _ in range(args.steps):
                trainer.train_step()
            steps_per_s[variant] = args.steps / (time.perf_counter() - start)

    demos = task.num_demos if bc.data.num_demos is None else bc.data.num_demos  # null: the task's recipe
    steps = bc.train.steps or task.train_steps
    evaluations = bc.eval.episodes + bc.train.eval_episodes * (steps // bc.train.eval_every)
    eval_s = args.eval_s_per_episode * evaluations
    data_s = sum(startup.values()) + demos * sum(per_demo.values())
    projected = {v: {"data_s": data_s, "train_s": steps / rate, "eval_s": eval_s, "total_min": (data_s + steps / rate + eval_s) / 60}
                 for v, rate in steps_per_s.items()}
    print(f"\n{args.task}: caches of {small} and {large} demos, stride {bc.data.frame_stride}, {bc.data.num_procs} processes")
    print("seconds per demo: " + ", ".join(f"{k} {v:.2f}" for k, v in per_demo.items()) + f" (total {sum(per_demo.values()):.2f})")
    print("start-up seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in startup.items()))
    for variant, rate in steps_per_s.items():
        p = projected[variant]
        print(f"{variant:>8}: {rate:.2f} steps/s at batch {bc.optim.batch_size}; default run ({demos} demos, {steps} steps): "
              f"data {p['data_s'] / 60:.1f} + train {p['train_s'] / 60:.1f} + eval {p['eval_s'] / 60:.1f} = {p['total_min']:.1f} min")
    write_text_atomic(args.output, json.dumps(
        {"task": args.task, "demos": [small, large], "frame_stride": bc.data.frame_stride, "seconds_per_demo": per_demo,
         "startup_s": startup, "timings": {str(n): t for n, t in timings.items()},
         "steps_per_s": steps_per_s, "batch_size": bc.optim.batch_size, "default_run": {"demos": demos, "steps": steps},
         "projected": projected}, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
