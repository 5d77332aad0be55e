"""Several runs' logged curves side by side: one panel per metric, one line per run, and the values as CSV.

    python benchmarks/training_curves.py --run "seed 1=runs/ablation/budget-ad7b9b9a/stc_src-k16-w4" \\
        --run "seed 1, query_norm=runs/ablation/budget-e12874e2/stc_src-k16-w4" \\
        [--metric loss_bc instruction_effect grad_norm.compressor.src] [--until 3000] --output outputs/benchmarks/curves

Reads each run's ``history.csv`` where training finished, else the CSV logger's per-metric files
(``csv/<name>/scalars/<metric>.csv``, written as training goes), so a run still training or stopped
early can be drawn. Writes ``<output>.png`` and ``<output>.csv`` (run, metric, step, value).
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crl.io import save_figure, with_extension, write_text_atomic  # noqa: E402


def read_curves(run: Path, metrics: list[str]) -> dict[str, list[tuple[int, float]]]:
    """``{metric: [(step, value), ...]}`` from ``history.csv``, else from the CSV logger's files."""
    history = run / "history.csv"
    curves: dict[str, list[tuple[int, float]]] = {m: [] for m in metrics}
    if history.exists():
        for row in csv.DictReader(history.open()):
            for m in metrics:
                if row.get(m):
                    curves[m].append((int(row["step"]), float(row[m])))
        return curves
    scalars = sorted(run.glob("csv/*/scalars"))
    if not scalars:
        raise FileNotFoundError(f"{run} has neither history.csv nor csv/<name>/scalars/: is it a training run's directory?")
    for m in metrics:
        path = scalars[0] / f"{m}.csv"
        if path.exists():
            curves[m] = [(int(float(step)), float(value)) for step, value in csv.reader(path.open())]
    return curves


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", action="append", required=True, metavar="LABEL=DIR", help="a run directory and its legend label")
    parser.add_argument("--metric", nargs="+", default=["loss_bc", "instruction_effect"])
    parser.add_argument("--until", type=int, default=None, help="draw steps up to this one")
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/training_curves"))
    args = parser.parse_args(argv)
    runs = []
    for spec in args.run:
        label, sep, directory = spec.rpartition("=")
        if not sep or not label:
            parser.error(f"--run {spec!r}: expected LABEL=DIR")
        if not Path(directory).is_dir():
            parser.error(f"--run {spec!r}: {directory} is not a directory")
        runs.append((label, Path(directory)))
    curves = {label: read_curves(run, args.metric) for label, run in runs}
    if args.until is not None:
        curves = {label: {m: [(s, v) for s, v in c if s <= args.until] for m, c in by.items()} for label, by in curves.items()}
    for label, by in curves.items():
        missing = [m for m, c in by.items() if not c]
        if missing:
            print(f"[curves] {label}: nothing logged for {missing}", flush=True)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(args.metric), figsize=(5 * len(args.metric), 3.6), squeeze=False)
    colours = {label: f"C{i}" for i, label in enumerate(curves)}  # one colour per run in every panel, logged there or not
    for ax, metric in zip(axes[0], args.metric):
        for label, by in curves.items():
            if by[metric]:
                ax.plot(*zip(*by[metric]), label=label, color=colours[label])
        ax.set_title(metric)
        ax.set_xlabel("step")
        ax.set_yscale("log")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    png = save_figure(fig, with_extension(args.output, ".png"))  # a dotted stem (curves-lr0.5) keeps its dots
    table = io.StringIO()
    writer = csv.writer(table)
    writer.writerow(["run", "metric", "step", "value"])
    writer.writerows([label, m, s, f"{v:.6g}"] for label, by in curves.items() for m, c in by.items() for s, v in c)
    table_path = write_text_atomic(with_extension(args.output, ".csv"), table.getvalue())
    print(f"wrote {png} and {table_path}")
    return curves


if __name__ == "__main__":
    main()
