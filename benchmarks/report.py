"""The README's results tables, from the canonical result files in ``benchmarks/results/`` (never by hand).

    python benchmarks/report.py            # rewrite the tables between the README's markers
    python benchmarks/report.py --check    # exit 1 if the README's tables differ from the files (a test runs this)

The success table: each row names one JSON a run wrote (``results.json`` of ``bc.py``, ``correct.py`` or
``finetune.py``, copied here under a descriptive name) and shows its held-out success, episodes, and wall time
split as the run recorded it; a new canonical result is one more line in :data:`ROWS`. The compute table: each
row one ``benchmarks/policy_latency.py`` JSON (:data:`LATENCY_ROWS`), ``stc_src`` against ``none``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
README = ROOT / "README.md"
START, END = "<!-- results:start (python benchmarks/report.py) -->", "<!-- results:end -->"
LATENCY_START, LATENCY_END = "<!-- latency:start (python benchmarks/report.py) -->", "<!-- latency:end -->"

#: (task, method, results file): the canonical figure of each task and method
ROWS = [
    ("PickCube", "BC (6,000 steps)", "bc-PickCube-6000.json"),
    ("PushCube", "BC", "bc-PushCube-full-episodes.json"),
    ("StackCube", "BC (10,000 steps)", "bc-StackCube-10000-seed1.json"),
    ("StackCube", "BC (10,000 steps), the run fine-tuned below", "bc-StackCube-2026-12-25.json"),
    ("StackCube", "+ residual SAC, 16,000 env steps, its first defaults (wall: fine-tuning only)", "finetune-StackCube-2026-12-25.json"),
    ("StackCube", "+ residual SAC, 16,000 env steps, the current defaults (TD3+BC anchor, fixed exploration, 40 expert episodes)",
     "finetune-StackCube-2026-12-25-anchor.json"),
    ("StackCube", "+ residual SAC, 40,000 env steps, the current defaults (the temperature fixed with the scale)",
     "finetune-StackCube-2026-12-25-fixed-temperature-40k.json"),
    ("StackCube", "+ chunk PPO on the L1 head (`finetune.algo=ppo`, std 0.05), 12,000 env steps", "finetune-StackCube-2026-12-25-ppo-head-12k.json"),
    ("PegInsertionSide", "BC 128 px + 4 DAgger rounds", "correct-PegInsertionSide-128px.json"),
    ("TwoRobotStackCube", "BC (800 demos; whole chunks, where the default re-plans every 4 steps)", "bc-TwoRobotStackCube-800demos.json"),
]


#: (scale, results file): ``benchmarks/policy_latency.py`` runs, stc_src against none in one process
LATENCY_ROWS = [
    ("1.0B LLaMA, ViT-B/14 at 224 px, 2 cameras (`--model llama1b_vitb`)", "policy_latency-llama1b_vitb.json"),
]


def _minutes(wall: dict | None) -> str:
    if not isinstance(wall, dict) or "total" not in wall:
        return "-"
    parts = " / ".join(f"{name} {seconds / 60:.1f}" for name, seconds in wall.items() if name != "total" and seconds >= 30)
    return f"{wall['total'] / 60:.1f}" + (f" ({parts})" if parts else "")


def row(task: str, method: str, name: str) -> str:
    data = json.loads((RESULTS / name).read_text())
    success = data["success_rate"]
    return (f"| {task} | {method} | **{100 * success:.0f}%** | {data.get('episodes', '-')} | {_minutes(data.get('wall_s'))} "
            f"| [`{name}`](benchmarks/results/{name}) |")


def table() -> str:
    head = ["| task | method | success | held-out episodes | wall min (parts) | results file |", "|---|---|---|---|---|---|"]
    return "\n".join(head + [row(*r) for r in ROWS])


def latency_row(scale: str, name: str) -> str:
    data = json.loads((RESULTS / name).read_text())
    by_variant = {r["variant"]: r for r in data["rows"]}
    none, stc = by_variant["none"], by_variant["stc_src"]
    return (f"| {scale} | {none['visual_tokens']} / {stc['visual_tokens']} | {data['stc_src_over_none_tokens']:.3f} "
            f"| {data['stc_src_over_none_macs']:.3f} | {none['latency_ms'] / 1000:.2f} / {stc['latency_ms'] / 1000:.2f} "
            f"| **{data['stc_src_over_none_latency']:.3f}** | [`{name}`](benchmarks/results/{name}) |")


def latency_table() -> str:
    head = ["| scale (random weights, fp32, CPU) | visual tokens none / stc_src | token ratio | counted MACs ratio "
            "| s per chunk none / stc_src | latency ratio | results file |", "|---|---|---|---|---|---|---|"]
    return "\n".join(head + [latency_row(*r) for r in LATENCY_ROWS])


def _between(text: str, start: str, end: str, body: str) -> str:
    if start not in text or end not in text:
        raise ValueError(f"README.md has no markers {start!r} ... {end!r}")
    before, rest = text.split(start, 1)
    _, after = rest.split(end, 1)
    return f"{before}{start}\n{body}\n{end}{after}"


def render(readme: str) -> str:
    return _between(_between(readme, START, END, table()), LATENCY_START, LATENCY_END, latency_table())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 where the README's table differs from the result files")
    args = parser.parse_args()
    text = README.read_text()
    updated = render(text)
    if args.check:
        if updated != text:
            print("README.md's results table differs from benchmarks/results: run python benchmarks/report.py", file=sys.stderr)
            return 1
        print("README.md's results table matches benchmarks/results")
        return 0
    README.write_text(updated)
    print(table(), latency_table(), sep="\n\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
