"""Latency of one chunk prediction and actions/s, ``none`` (OFT baseline) vs ``stc_src``, side by side.

    python benchmarks/policy_latency.py [--model cpu] [--repeats 50] [--threads 2] [--output outputs/benchmarks/policy_latency.json]
    python benchmarks/policy_latency.py --model llama1b_vitb --repeats 3 --warmup 1 \
        --output benchmarks/results/policy_latency-llama1b_vitb.json      # the paper's claim, where the LLM dominates

Batch 1 (one env step), eval mode, no grad, random weights. actions/s is OpenVLA-OFT's metric: chunk length /
latency of one forward pass. Variants alternate within each repeat, so machine noise hits both alike. The
latency ratio stc_src / none is reported beside the visual-token ratio and the counted MACs ratio
(crl.modules.flops): on the tiny CPU default the compressor costs more than its fewer tokens save; at
``--model llama1b_vitb`` (a 1.0B LLaMA, a ViT-B tower) the language model's share decides.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from crl.io import write_text_atomic  # noqa: E402
from crl.modules.factory import load_config_group, policy_from_config  # noqa: E402
from crl.modules.flops import count_macs  # noqa: E402

VARIANTS = ("none", "stc_src")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="cpu")
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=5, help="untimed passes of each variant first")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--action-dim", type=int, default=None, help="default: the model config's, else 4")
    parser.add_argument("--proprio-dim", type=int, default=None, help="default: the model config's, else 20")
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/policy_latency.json"))
    args = parser.parse_args()
    if args.repeats < 1 or args.warmup < 0 or args.threads < 1:
        raise ValueError(f"--repeats {args.repeats} and --threads {args.threads} must be >= 1, --warmup {args.warmup} >= 0")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    model_cfg = load_config_group("model", args.model)
    args.action_dim = args.action_dim or model_cfg.get("action_dim") or 4
    args.proprio_dim = args.proprio_dim if args.proprio_dim is not None else (model_cfg.get("proprio_dim") or 20)
    policies = {
        v: policy_from_config(model_cfg, load_config_group("compressor", v), action_dim=args.action_dim, proprio_dim=args.proprio_dim).eval()
        for v in VARIANTS
    }
    size = policies["stc_src"].config.vision.image_size
    td = TensorDict(
        {
            "observation": {
                "image": {c: torch.randint(0, 256, (3, size, size), dtype=torch.uint8) for c in policies["stc_src"].config.cameras},
                "state": torch.randn(args.proprio_dim),
            },
            "language_instruction": "pick up the red cube and move it to the goal",
        },
        batch_size=[],
    )
    times: dict[str, list[float]] = {v: [] for v in VARIANTS}
    with torch.inference_mode():
        for policy in policies.values():  # warm-up
            for _ in range(args.warmup):
                policy(td.clone())
        for _ in range(args.repeats):
            for v, policy in policies.items():
                start = time.perf_counter()
                policy(td.clone())
                times[v].append(time.perf_counter() - start)

    rows = []
    for v, policy in policies.items():
        latency = statistics.median(times[v])
        chunk = policy.config.chunk_size
        rows.append(
            {
                "variant": v,
                "visual_tokens": policy.config.visual_tokens,
                "latency_ms": 1e3 * latency,
                "latency_ms_p90": 1e3 * sorted(times[v])[int(0.9 * len(times[v]))],
                "actions_per_s": chunk / latency,
                "chunk_size": chunk,
                "gmacs_per_chunk": count_macs(policy.config, text_tokens=45)["total"] / 1e9,
                "parameters": sum(p.numel() for p in policy.parameters()),
            }
        )
    ratio = rows[1]["latency_ms"] / rows[0]["latency_ms"]
    token_ratio = rows[1]["visual_tokens"] / rows[0]["visual_tokens"]
    macs_ratio = rows[1]["gmacs_per_chunk"] / rows[0]["gmacs_per_chunk"]
    print(f"\nmodel={args.model}, batch 1, {args.threads} threads, median of {args.repeats}")
    print(f"{'variant':>8} {'tokens':>6} {'latency ms':>10} {'p90 ms':>7} {'actions/s':>9} {'GMACs':>7} {'params':>9}")
    for r in rows:
        print(f"{r['variant']:>8} {r['visual_tokens']:>6} {r['latency_ms']:10.2f} {r['latency_ms_p90']:7.2f} {r['actions_per_s']:9.1f} {r['gmacs_per_chunk']:7.3f} {r['parameters']:9d}")
    print(f"stc_src / none: latency {ratio:.3f}, visual tokens {token_ratio:.3f}, counted MACs {macs_ratio:.3f}")
    write_text_atomic(args.output, json.dumps(
        {"model": args.model, "threads": args.threads, "repeats": args.repeats, "torch": torch.__version__, "rows": rows,
         "stc_src_over_none_latency": ratio, "stc_src_over_none_tokens": token_ratio, "stc_src_over_none_macs": macs_ratio},
        indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
