"""Steps/s of raw ManiSkill and of crl's TorchRL env, same task, settings and actions.

Each measurement runs in its own process (one simulator per process, and a clean peak-RSS
reading), alternating raw and crl so that machine noise hits both alike. Prints a table and
writes JSON.

    python benchmarks/env_throughput.py [--task PickCube] [--state-steps 3000] [--rgb-steps 300]
        [--image-size 128] [--repeats 2] [--output outputs/benchmarks/env_throughput.json]

Target: the crl wrapper costs under 5% of raw ManiSkill's speed.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crl.io import write_text_atomic  # noqa: E402


def _measure(impl: str, task: str, obs_mode: str, steps: int, image_size: int, queue) -> None:
    import warnings

    warnings.filterwarnings("ignore")
    import torch

    from crl.envs import ManiSkillEnv, get_task
    from crl.envs.vulkan import configure_vulkan

    torch.manual_seed(0)
    spec = get_task(task)
    if impl == "raw":
        configure_vulkan()
        import gymnasium as gym

        from crl.envs.registered import register_tasks

        register_tasks()

        raw = gym.make(
            spec.env_id,
            obs_mode=obs_mode,
            control_mode=spec.control_mode,
            max_episode_steps=spec.max_episode_steps,
            robot_uids=spec.robot_uids,
            sensor_configs=dict(width=image_size, height=image_size, shader_pack="minimal"),
            sim_backend="physx_cpu",
            render_backend="cpu",
        )
        actions = torch.rand(steps, *raw.action_space.shape) * 2 - 1
        raw.reset(seed=0)
        for a in actions[:10]:  # warm-up, as for crl below
            raw.step(a)
        raw.reset(seed=0)
        start = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = raw.step(a)
            if bool(terminated) or bool(truncated):
                raw.reset()
        elapsed = time.perf_counter() - start
        raw.close()
    else:
        env = ManiSkillEnv(task, obs_mode=obs_mode, image_size=image_size)
        actions = torch.rand(steps, *env.action_spec.shape) * 2 - 1
        env.set_seed(0)
        td = env.reset()
        for a in actions[:10]:
            _, td = env.step_and_maybe_reset(td.set("action", a))
        env.set_seed(0)
        td = env.reset()
        start = time.perf_counter()
        for a in actions:  # what a TorchRL collector does each step
            _, td = env.step_and_maybe_reset(td.set("action", a))
        elapsed = time.perf_counter() - start
        env.close()
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    queue.put({"steps_per_s": steps / elapsed, "peak_rss_mb": peak_mb})


def measure(impl: str, task: str, obs_mode: str, steps: int, image_size: int) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_measure, args=(impl, task, obs_mode, steps, image_size, queue))
    proc.start()
    result = queue.get()
    proc.join()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="PickCube")
    parser.add_argument("--state-steps", type=int, default=3000)
    parser.add_argument("--rgb-steps", type=int, default=300)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/env_throughput.json"))
    args = parser.parse_args()

    rows = []
    for obs_mode, steps in (("state", args.state_steps), ("rgb", args.rgb_steps)):
        runs: dict[str, list[dict]] = {"raw": [], "crl": []}
        for _ in range(args.repeats):
            for impl in ("raw", "crl"):
                runs[impl].append(measure(impl, args.task, obs_mode, steps, args.image_size))
        row = {"task": args.task, "obs_mode": obs_mode, "steps": steps, "image_size": args.image_size}
        for impl, results in runs.items():
            row[f"{impl}_steps_per_s"] = statistics.median(r["steps_per_s"] for r in results)
            row[f"{impl}_steps_per_s_all"] = [round(r["steps_per_s"], 1) for r in results]
            row[f"{impl}_peak_rss_mb"] = max(r["peak_rss_mb"] for r in results)
        row["crl_over_raw"] = row["crl_steps_per_s"] / row["raw_steps_per_s"]
        row["wrapper_overhead_pct"] = 100 * (1 - row["crl_over_raw"])
        rows.append(row)

    print(f"\n{args.task}, {args.repeats} runs each (median), {os.cpu_count()} cores, image {args.image_size}px")
    print(f"{'obs':>6} {'raw steps/s':>12} {'crl steps/s':>12} {'crl/raw':>8} {'overhead':>9} {'raw RSS MB':>11} {'crl RSS MB':>11}")
    for r in rows:
        print(
            f"{r['obs_mode']:>6} {r['raw_steps_per_s']:12.1f} {r['crl_steps_per_s']:12.1f} {r['crl_over_raw']:8.3f} "
            f"{r['wrapper_overhead_pct']:8.1f}% {r['raw_peak_rss_mb']:11.0f} {r['crl_peak_rss_mb']:11.0f}"
        )
    write_text_atomic(args.output, json.dumps({"rows": rows}, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
