"""Data-parallel training throughput: samples/s of crl's trainer in 1 and N torchrun processes.

Each configuration is a real ``torchrun --standalone --nproc_per_node=N`` job running
the training loop (:func:`crl.training.behaviour_cloning_trainer`; DDP over gloo on CPU, NCCL on GPUs) on the CPU model with the same
global batch; rows are synthetic (random 64 px frames, state and chunks: the step's cost does not
depend on their content). One process gets every core (``torch`` threads = cores), N processes
share them (cores / N threads each), so the ratio says what DDP buys on this machine, not on N
machines.

    python benchmarks/ddp_scaling.py [--procs 1 2] [--steps 30] [--batch-size 64] [--output outputs/benchmarks/ddp_scaling.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def worker(args) -> None:
    """One rank: build the trainer, warm up, time ``--steps`` steps, rank 0 writes the figures."""
    import torch
    from tensordict import TensorDict

    from crl import keys
    from crl.data.dataset import DemoDataset
    from crl.distributed import Distributed
    from crl.modules.factory import load_config_group, policy_from_config
    from crl.training import TrainConfig, behaviour_cloning_trainer

    dist = Distributed.from_environment(args.device)
    torch.manual_seed(0)
    n, size, proprio, chunk, action = 1024, 64, 16, 8, 4
    data = TensorDict({
        (*keys.IMAGE_KEY, "base_camera"): torch.randint(0, 256, (n, 3, size, size), dtype=torch.uint8),
        keys.STATE_KEY: torch.randn(n, proprio), keys.ACTION_CHUNK_KEY: torch.randn(n, chunk, action),
        keys.ACTION_IS_PAD_KEY: torch.zeros(n, chunk, dtype=torch.bool),
    }, [n])
    stats = {"state_mean": torch.zeros(proprio), "state_std": torch.ones(proprio),
             "action_mean": torch.zeros(action), "action_std": torch.ones(action)}
    dataset = DemoDataset(data, "pick up the red cube and move it to the goal", stats, seeds=[])
    policy = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"),
                                action_dim=action, proprio_dim=proprio)
    cfg = TrainConfig(steps=10**6, batch_size=args.batch_size, eval_episodes=0, checkpoint_every=10**6, log_every=10**6)
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = behaviour_cloning_trainer(policy, dataset, cfg, run_dir=run_dir, task="PickCube", device=args.device, dist=dist)
        for _ in range(3):  # warm-up: allocator, DDP buckets
            trainer.train_step()
        dist.barrier()
        start = time.perf_counter()
        for _ in range(args.steps):
            trainer.train_step()
        elapsed = time.perf_counter() - start
    if dist.is_main:
        Path(args.worker_output).write_text(json.dumps({
            "processes": dist.world_size, "threads_per_process": torch.get_num_threads(), "global_batch": args.batch_size,
            "steps": args.steps, "seconds": elapsed, "steps_per_s": args.steps / elapsed,
            "samples_per_s": args.steps * args.batch_size / elapsed, "device": args.device,
        }))
    dist.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--procs", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--output", default="outputs/benchmarks/ddp_scaling.json")
    parser.add_argument("--worker-output", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker_output:
        return worker(args)
    for procs in args.procs:
        if procs < 1 or args.batch_size % procs:
            raise SystemExit(f"--procs {procs}: must be >= 1 and divide --batch-size {args.batch_size}")

    cores = os.cpu_count() or 1
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for procs in args.procs:
            out = Path(tmp) / f"{procs}.json"
            threads = max(1, cores // procs)
            cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={procs}", __file__,
                   "--steps", str(args.steps), "--batch-size", str(args.batch_size), "--device", args.device,
                   "--worker-output", str(out)]
            print(f"[ddp_scaling] {procs} process(es) x {threads} thread(s): {args.steps} steps of global batch {args.batch_size}", flush=True)
            subprocess.run(cmd, check=True, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": str(threads)})
            runs.append(json.loads(out.read_text()))
            print(f"[ddp_scaling]   {runs[-1]['samples_per_s']:.1f} samples/s", flush=True)
    base = runs[0]["samples_per_s"]
    report = {"cores": cores, "runs": runs, "ratio_to_first": [r["samples_per_s"] / base for r in runs],
              "command": " ".join([Path(sys.executable).name, *sys.argv])}
    from crl.io import write_text_atomic

    output = ROOT / args.output
    output.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(output, json.dumps(report, indent=2))
    for run, ratio in zip(runs, report["ratio_to_first"]):
        print(f"{run['processes']} process(es): {run['samples_per_s']:.1f} samples/s ({ratio:.2f}x)")
    print(f"wrote {output}")


if __name__ == "__main__":
    main()
