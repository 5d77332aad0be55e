"""Correction-collection throughput: env steps/s with 1 and N simulator processes.

What a DAgger round of ``scripts/correct.py`` runs (``correct.collectors=N``): the task's RGB env
with the expert's labeller (a second, render-free simulator) and the chunked policy beta-mixed with
the expert, through TorchRL's ``Collector`` (N = 1) or ``MultiSyncCollector`` (N simulator
processes, spawned); with ``--backend distributed`` through TorchRL's ``DistributedCollector``
(``correct.collector=distributed``: N workers in a gloo group, started here as processes; its first
batch includes the layout batch it runs in this process first). The policy is the CPU model with random weights (its cost per chunk is the
trained one's). The first batch (process start, scene build) is timed apart from the steady ones.

    python benchmarks/collector_scaling.py [--task PickCube] [--collectors 1 2] [--frames 160] [--output outputs/benchmarks/collector_scaling.json]
    python benchmarks/collector_scaling.py --backend local distributed   # both collector kinds, each with 1 and 2 processes
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from crl.correction import make_correction_collector  # noqa: E402
from crl.envs import get_task  # noqa: E402
from crl.experts import ExpertMixer  # noqa: E402
from crl.io import write_text_atomic  # noqa: E402
from crl.modules.factory import load_config_group, policy_from_config  # noqa: E402


def measure(task: str, collectors: int, frames: int, batches: int, backend: str = "local") -> dict:
    torch.manual_seed(0)
    spec = get_task(task)
    from crl.envs import ManiSkillEnv

    probe = ManiSkillEnv(task, obs_mode="rgb", image_size=64)
    proprio_dim = probe.observation_spec["observation", "state"].shape[-1]
    probe.close()
    policy = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"),
                                action_dim=4 * spec.num_agents, proprio_dim=proprio_dim, proprio=list(spec.proprio or []) or None,
                                camera_views=spec.camera_views).eval()
    mixer = ExpertMixer(0.5)
    start = time.perf_counter()
    collector = make_correction_collector(task, policy, ExpertMixer.chunked_actor(policy, mixer), frames_per_batch=frames,
                                          total_frames=frames * (batches + 1), collectors=collectors, seed=0, backend=backend)
    times = []
    try:
        tick = start
        for batch in collector:
            assert batch.numel() == frames
            now = time.perf_counter()
            times.append(now - tick)
            tick = now
    finally:
        collector.shutdown()
    steady = times[1:]
    return {"backend": backend, "collectors": collectors, "frames_per_batch": frames, "first_batch_s": times[0],
            "steady_batches": len(steady), "steps_per_s": frames * len(steady) / sum(steady)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PickCube")
    parser.add_argument("--collectors", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--frames", type=int, default=160, help="env steps per batch (all processes together)")
    parser.add_argument("--batches", type=int, default=2, help="steady batches timed after the first")
    parser.add_argument("--backend", nargs="+", default=["local"], choices=["local", "distributed"],
                        help="local: Collector / MultiSyncCollector; distributed: TorchRL's DistributedCollector (correct.collector)")
    parser.add_argument("--output", default="outputs/benchmarks/collector_scaling.json")
    args = parser.parse_args()
    get_task(args.task)  # an unknown task, before any process starts
    for n in args.collectors:
        if n < 1 or args.frames % n:
            raise SystemExit(f"--collectors {n}: must be >= 1 and divide --frames {args.frames}")
    runs = []
    for backend in args.backend:
        for n in args.collectors:
            print(f"[collector_scaling] {args.task}, {backend}: {n} simulator process(es), {args.batches + 1} batches of "
                  f"{args.frames} steps", flush=True)
            runs.append(measure(args.task, n, args.frames, args.batches, backend))
            print(f"[collector_scaling]   {runs[-1]['steps_per_s']:.1f} env steps/s (first batch {runs[-1]['first_batch_s']:.0f} s)", flush=True)
    base = runs[0]["steps_per_s"]
    report = {"task": args.task, "cores": os.cpu_count(), "runs": runs, "ratio_to_first": [r["steps_per_s"] / base for r in runs],
              "command": " ".join(["python", *sys.argv])}
    output = ROOT / args.output
    output.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(output, json.dumps(report, indent=2))
    for run, ratio in zip(runs, report["ratio_to_first"]):
        print(f"{run['backend']}, {run['collectors']} collector process(es): {run['steps_per_s']:.1f} env steps/s ({ratio:.2f}x)")
    print(f"wrote {output}")


if __name__ == "__main__":
    main()
