"""How much exploration a BC policy tolerates: the success of residual fine-tuning's collection at step 0.

Residual fine-tuning (``scripts/finetune.py``) starts from a residual whose mean is 0 (the BC policy)
and explores with a Tanh-normal of pre-tanh standard deviation ``finetune.init_std``, scaled by
``finetune.alpha`` of each action dimension's half-range, at every step. Under the sparse reward the
critic learns only from the successes that exploration leaves, so the success of the collection at
step 0 bounds what the run can learn from. This measures it for each ``init_std`` through the run's
own collector (TorchRL's ``MultiSyncCollector`` over ``--collectors`` simulator processes, the residual
env of :mod:`crl.finetune.env`), on training seeds from 4,000,000 (disjoint from the demos', the
evaluation's 1,000,000 up, the validation's 2,000,000 up and the residual demos' 3,000,000 up). Episodes
still running at the end are not counted; success once per episode (episodes end at success).

    python benchmarks/residual_exploration.py --init runs/bc/StackCube-stc_src-seed0 [--env StackCube] \
        [--init-std 0.5 0.2 0.1 0.05] [--episodes 40] [--output benchmarks/results/residual_exploration-StackCube.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from crl import keys  # noqa: E402
from crl.io import write_text_atomic  # noqa: E402

SEED = 4_000_000


def measure(factory, sizes: dict, init_std: float, *, alpha: float, replan: int | None, episodes: int, collectors: int,
            frames: int, max_steps: int) -> dict:
    from crl.finetune import FinetuneConfig, ResidualAgent
    from crl.finetune.run import make_collector

    cfg = FinetuneConfig(alpha=alpha, init_std=init_std, collectors=collectors, frames_per_batch=frames)
    torch.manual_seed(0)
    agent = ResidualAgent(cfg.residual_config(sizes, replan_interval=replan, privileged=[], base=""))
    started = time.perf_counter()
    collector = make_collector(factory, agent.actor, cfg, SEED)
    ended = solved = steps = 0
    lengths, magnitude = [], []
    try:
        for batch in collector:
            done = batch.get(("next", keys.DONE_KEY)).reshape(-1)
            success = batch.get(("next", keys.SUCCESS_KEY)).reshape(-1)
            ended, solved, steps = ended + int(done.sum()), solved + int((done & success).sum()), steps + batch.numel()
            magnitude.append(batch.get(keys.ACTION_KEY).abs().mean().item())
            step_count = batch.get(("next", "step_count"), None)
            if step_count is not None:
                lengths += step_count.reshape(-1)[done].tolist()
            print(f"[residual_exploration] init_std {init_std}: {steps} env steps, {solved}/{ended} episodes solved", flush=True)
            if ended >= episodes or steps >= max_steps:
                break
    finally:
        collector.shutdown()
    rate = solved / max(ended, 1)
    return {"init_std": init_std, "episodes": ended, "successes": solved, "success_rate": rate,
            "standard_error": math.sqrt(rate * (1 - rate) / max(ended, 1)), "env_steps": steps,
            "mean_abs_residual": sum(magnitude) / max(len(magnitude), 1), "wall_s": time.perf_counter() - started}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--init", required=True, help="a BC run or policy directory")
    parser.add_argument("--env", default="StackCube")
    parser.add_argument("--init-std", type=float, nargs="+", default=[0.5, 0.2, 0.1, 0.05])
    parser.add_argument("--alpha", type=float, default=0.25)
    parser.add_argument("--episodes", type=int, default=40, help="completed episodes per setting (at least)")
    parser.add_argument("--collectors", type=int, default=2)
    parser.add_argument("--frames", type=int, default=200, help="env steps per collection, all processes together")
    parser.add_argument("--output", default=None, help="default: benchmarks/results/residual_exploration-<env>.json")
    args = parser.parse_args()
    bad = [s for s in args.init_std if not s > 0]
    if bad or args.episodes < 1 or args.frames % args.collectors:
        raise SystemExit(f"--init-std {args.init_std} must be > 0, --episodes {args.episodes} >= 1, --frames {args.frames} divisible "
                         f"by --collectors {args.collectors}")

    from crl.envs import get_task
    from crl.finetune.env import residual_env_factory, residual_sizes
    from crl.modules.policy import CompressorVLAPolicy
    from crl.pipeline import resolve_policy_dir
    from crl.run_spec import RunSpec

    task = get_task(args.env)
    init = resolve_policy_dir(Path(args.init))
    policy = CompressorVLAPolicy.from_pretrained(init)
    replan = RunSpec.resolve(args.env, chunk_size=policy.config.chunk_size).replan_interval
    factory = residual_env_factory(args.env, str(init), alpha=args.alpha, replan_interval=replan, privileged=[])
    probe = factory()
    sizes = residual_sizes(probe)
    probe.close()
    runs = [measure(factory, sizes, s, alpha=args.alpha, replan=replan, episodes=args.episodes, collectors=args.collectors,
                    frames=args.frames, max_steps=args.episodes * task.max_episode_steps * 2) for s in args.init_std]
    report = {"task": args.env, "init": str(init), "alpha": args.alpha, "replan_interval": replan, "collectors": args.collectors,
              "seed": SEED, "success": "once per episode (episodes end at success); episodes running at the end not counted",
              "runs": runs, "cores": os.cpu_count(), "command": " ".join(["python", *sys.argv])}
    output = ROOT / (args.output or f"benchmarks/results/residual_exploration-{args.env}.json")
    output.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(output, json.dumps(report, indent=2))
    for run in runs:
        print(f"init_std {run['init_std']}: {run['success_rate']:.0%} +- {run['standard_error']:.0%} of {run['episodes']} episodes "
              f"(mean |r| {run['mean_abs_residual']:.3f}, {run['wall_s']:.0f} s)")
    print(f"wrote {output}")


if __name__ == "__main__":
    main()
