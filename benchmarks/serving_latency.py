"""Per-request latency of a policy behind scripts/serve.py on loopback, beside the same policy in the process.

    python benchmarks/serving_latency.py [--checkpoint DIR] [--requests 1000] [--threads 1] \
        [--output outputs/benchmarks/serving_latency.json]

One fixed observation (random frames and state, seeded), the same policy on both sides (``--checkpoint``, or the
random-weights ``configs/model/cpu.yaml`` policy saved to a temporary directory), the server in its own process
(``scripts/serve.py threads=N``) and the client here. Two kinds of request, alternating with their in-process
twins request by request so that machine noise hits both alike:

- ``chunk``: a fresh chunk each request (``mode: chunk``) against ``policy(td)``: the policy's forward pass plus
  the transport (msgpack, the websocket, the other process's scheduling);
- ``action``: the next action (``Client.act``; the server re-plans every ``replan_interval`` requests) against
  crl's closed-loop actor stepping in the process: what a robot loop pays per control step.

Median, p99 and mean per request; ``overhead_ms`` is the server's median minus the process's. The chunks and
the actions are also compared bit for bit (``identical``). Writes JSON and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from crl.io import write_text_atomic  # noqa: E402
from crl.modules import CompressorVLAPolicy, make_closed_loop_actor  # noqa: E402
from crl.modules.factory import load_config_group, policy_from_config  # noqa: E402
from crl.serving import Client  # noqa: E402
from crl.serving.remote import latency_ms  # noqa: E402
from crl.serving.requests import parse_request  # noqa: E402
from crl.serving.server import request_bytes, start_server_process  # noqa: E402
from crl.serving.session import ClosedLoopSession  # noqa: E402

INSTRUCTION = "pick up the red cube and move it to the goal"


def fixed_observation(metadata: dict, seed: int = 0) -> dict:
    """One request's observation for the served policy: random frames and state, the same every call."""
    g = np.random.default_rng(seed)
    images, size = metadata["images"], (3, metadata["images"]["height"], metadata["images"]["width"])
    return {"images": {c: g.integers(0, 256, size, dtype=np.uint8) for c in images["cameras"]},
            "state": g.standard_normal(metadata["state"]["size"]).astype(np.float32), "instruction": INSTRUCTION}


def measure(policy: CompressorVLAPolicy, client: Client, requests: int, warmup: int) -> dict:
    """Both kinds of request, each server call right after its in-process twin; the timings in seconds."""
    meta = client.metadata
    message = fixed_observation(meta)
    inputs = dict(cameras=meta["images"]["cameras"], image_size=(meta["images"]["height"], meta["images"]["width"]),
                  state_size=meta["state"]["size"])
    observation = parse_request(message, **inputs).observation
    session = ClosedLoopSession(make_closed_loop_actor(policy, meta["action"]["replan_interval"]))
    times = {kind: {"in_process": [], "server": []} for kind in ("chunk", "action")}
    identical = True
    for i in range(warmup + requests):
        timed = {}
        start = time.perf_counter()
        with torch.no_grad():
            local_chunk = policy(observation.copy())["vla_action", "chunk"]
        timed["chunk", "in_process"] = time.perf_counter() - start
        start = time.perf_counter()
        served_chunk = client.chunk(**message)
        timed["chunk", "server"] = time.perf_counter() - start
        start = time.perf_counter()
        local_action, _ = session.act(observation, reset=i == 0)
        timed["action", "in_process"] = time.perf_counter() - start
        start = time.perf_counter()
        served_action = client.act(**message, reset=i == 0)
        timed["action", "server"] = time.perf_counter() - start
        identical &= served_chunk.tobytes() == local_chunk.numpy().tobytes() and served_action.tobytes() == local_action.numpy().tobytes()
        if i >= warmup:
            for (kind, side), seconds in timed.items():
                times[kind][side].append(seconds)
    return {"times": times, "identical": identical}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=None, help="a policy or run directory; default: configs/model/cpu.yaml, random weights")
    parser.add_argument("--requests", type=int, default=1000, help="timed requests of each kind")
    parser.add_argument("--warmup", type=int, default=20, help="untimed requests of each kind first")
    parser.add_argument("--threads", type=int, default=1, help="torch threads, here and in the server")
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/serving_latency.json"))
    args = parser.parse_args()
    if args.requests < 1 or args.warmup < 0 or args.threads < 1:
        raise ValueError(f"--requests {args.requests} and --threads {args.threads} must be >= 1, --warmup {args.warmup} >= 0")
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="crl-serving-latency-") as tmp:
        if args.checkpoint is None:
            torch.manual_seed(0)
            policy = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), action_dim=4,
                                        proprio_dim=20)
            checkpoint = policy.save_pretrained(Path(tmp) / "policy")
        else:
            from crl.pipeline import resolve_policy_dir

            checkpoint = resolve_policy_dir(args.checkpoint)
        policy = CompressorVLAPolicy.from_pretrained(checkpoint).eval()
        process, port = start_server_process(checkpoint, f"threads={args.threads}", env={**os.environ, "OMP_NUM_THREADS": str(args.threads)})
        try:
            with Client("127.0.0.1", port) as client:
                meta = client.metadata
                result = measure(policy, client, args.requests, args.warmup)
        finally:
            process.terminate()
            process.wait(30)

    rows = {}
    for kind, sides in result["times"].items():
        local, served = latency_ms(sides["in_process"]), latency_ms(sides["server"])
        rows[kind] = {"in_process": local, "server": served, "overhead_ms": served["median"] - local["median"]}
    report = {
        "checkpoint": str(args.checkpoint) if args.checkpoint else "configs/model/cpu.yaml, random weights",
        "threads": args.threads, "requests": args.requests, "warmup": args.warmup, "torch": torch.__version__,
        "replan_interval": meta["action"]["replan_interval"], "chunk_size": meta["action"]["chunk_size"],
        "request_bytes": request_bytes(policy), "identical": result["identical"], "rows": rows,
    }
    print(f"\n{report['checkpoint']}, {args.threads} thread(s), {args.requests} requests of each kind, loopback "
          f"(re-plan every {report['replan_interval']} of {report['chunk_size']})")
    print(f"{'request':>8} {'where':>10} {'median ms':>9} {'p99 ms':>8} {'mean ms':>8}")
    for kind, row in rows.items():
        for side in ("in_process", "server"):
            r = row[side]
            print(f"{kind:>8} {side:>10} {r['median']:9.3f} {r['p99']:8.3f} {r['mean']:8.3f}")
        print(f"{kind:>8} {'overhead':>10} {row['overhead_ms']:9.3f}")
    print(f"bit-identical through the server: {result['identical']}")
    write_text_atomic(args.output, json.dumps(report, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
