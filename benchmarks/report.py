"""The README's results table, from the canonical result files in ``benchmarks/results/`` (never by hand).

    python benchmarks/report.py            # rewrite the table between the README's results markers
    python benchmarks/report.py --check    # exit 1 if the README's table differs from the files (a test runs this)

Each row names one JSON a run wrote (``results.json`` of ``bc.py``, ``correct.py`` or ``finetune.py``,
copied here under a descriptive name); the table shows its held-out success, episodes, and wall time split
as the run recorded it. A new canonical result is one more line in :data:`ROWS`.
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

#: (task, method, results file): the canonical figure of each task and method
ROWS = [
    ("PickCube", "BC (6,000 steps)", "bc-PickCube-s24.json"),
    ("PushCube", "BC", "bc-PushCube-full-episodes-s27.json"),
    ("StackCube", "BC (10,000 steps)", "bc-StackCube-10000-seed1.json"),
    ("PegInsertionSide", "BC 128 px + 4 DAgger rounds", "correct-PegInsertionSide-128px-s34.json"),
    ("TwoRobotStackCube", "BC (800 demos; whole chunks, where the default re-plans every 4 steps)", "bc-TwoRobotStackCube-800demos.json"),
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


def render(readme: str) -> str:
    if START not in readme or END not in readme:
        raise ValueError(f"README.md has no results markers ({START!r} ... {END!r})")
    before, rest = readme.split(START, 1)
    _, after = rest.split(END, 1)
    return f"{before}{START}\n{table()}\n{END}{after}"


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
    print(table())
    return 0


if __name__ == "__main__":
    sys.exit(main())
