"""A run's logged rows as files: ``history.csv`` and the training curve."""

from __future__ import annotations

import csv
from pathlib import Path

from crl.io import save_figure

__all__ = ["write_history_csv", "plot_history"]


def write_history_csv(history: list[dict], path: Path) -> None:
    """All logged rows in one CSV (columns: every key that appears)."""
    columns = sorted({k for row in history for k in row}, key=lambda k: (k != "step", k))
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(history)


def plot_history(history: list[dict], path: Path) -> None:
    """The training curve: loss and evaluation success against steps, as a PNG (and the
    instruction effect, where the rows have several instructions, and each proprio entry's effect)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    names = sorted({k for r in history for k in r if k.startswith("loss_")})
    for name in names:  # every loss entry the phase logged (behaviour cloning: loss_bc, the L1 on normalised chunks)
        curve = [(r["step"], r[name]) for r in history if name in r]
        ax.plot(*zip(*curve), label="L1 loss (normalised)" if name == "loss_bc" else name,
                **({"color": "tab:blue"} if name == "loss_bc" else {}))
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    effect = [(r["step"], r["instruction_effect"]) for r in history if "instruction_effect" in r]
    if effect:
        ax.plot(*zip(*effect), label="instruction effect (chunk change, std units)", color="tab:orange")
    entries = sorted({k.removeprefix("state_effect.") for r in history for k in r if k.startswith("state_effect.")})
    for entry in entries:  # each proprio entry's effect (state_effects), dashed
        ax.plot(*zip(*[(r["step"], r[f"state_effect.{entry}"]) for r in history if f"state_effect.{entry}" in r]),
                "--", linewidth=1, label=f"{entry} effect")
    evals = [(r["step"], r["eval_success"]) for r in history if "eval_success" in r]
    if evals:
        ax2 = ax.twinx()
        ax2.plot(*zip(*evals), "o-", label="closed-loop success", color="tab:green")
        ax2.set_ylabel("success rate")
        ax2.set_ylim(-0.02, 1.02)
    if effect or entries or len(names) > 1:
        ax.set_ylabel("loss; input effects" if effect or entries else "loss")
        ax.legend(loc="lower left", fontsize=8)
    ax.set_title("behaviour cloning")
    fig.tight_layout()
    save_figure(fig, path)

