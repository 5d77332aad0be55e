"""A correction run's record: ``rounds.csv`` and the success-per-round figure."""

from __future__ import annotations

from pathlib import Path

from crl.io import save_figure


def write_rounds_csv(rounds: list[dict], path: Path) -> None:
    """One row per round (subgoal rates as columns)."""
    from crl.training import write_history_csv

    flat = [{**{k: v for k, v in r.items() if k != "subgoal_rates"},
             **{f"eval_{k}": v for k, v in r.get("subgoal_rates", {}).items()}} for r in rounds]
    write_history_csv(flat, path)


def round_success_label(rounds: list[dict]) -> str:
    """The round curve's axis: the seed block every round evaluated (the validation seeds under
    ``scripts/correct.py``, not the final test block), where they all name the same one."""
    seeds = {tuple(r.get("eval_seeds", ())) for r in rounds}
    if len(seeds) == 1 and len(first_last := seeds.pop()) == 2:
        return f"episodes reaching it, seeds {first_last[0]}..{first_last[1]}"
    return "episodes reaching it, round evaluation"


def round_curves(evaluated: list[dict]) -> dict[str, list[float]]:
    """The curves of evaluated rounds: ``success`` and every subgoal rate that all of them report (e.g.
    PegInsertionSide's ``is_peg_grasped``: where success stays ~0 the subgoals are what moves)."""
    curves = {"success": [r["success_rate"] for r in evaluated]}
    rates = [r.get("subgoal_rates") or {} for r in evaluated]
    shared = [key for key in rates[0] if key != "success" and all(key in r for r in rates)] if rates else []
    return curves | {key: [r[key] for r in rates] for key in shared}


def plot_rounds(rounds: list[dict], path: Path) -> None:
    """Success (solid) and the subgoal rates (dashed) against round and against wall time, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    evals = [r for r in rounds if "success_rate" in r]
    fig, (by_round, by_time) = plt.subplots(1, 2, figsize=(9, 3.5), sharey=True)
    numbers, minutes = [r["round"] for r in evals], [r["wall_s"] / 60 for r in evals]
    for name, curve in round_curves(evals).items():
        style = dict(color="tab:green") if name == "success" else dict(linestyle="--", alpha=0.8)
        by_round.plot(numbers, curve, marker="o", label=name, **style)
        by_time.plot(minutes, curve, marker="o", label=name, **style)
    by_round.xaxis.set_major_locator(MaxNLocator(integer=True))  # rounds, not fractions of one
    by_round.set_xlabel("correction round (0: the starting policy)")
    by_round.set_ylabel(round_success_label(evals))
    by_round.set_ylim(-0.02, 1.02)
    by_round.legend(fontsize="small")
    by_time.set_xlabel("wall time of the correction phase (min)")
    fig.suptitle("DAgger")
    fig.tight_layout()
    save_figure(fig, path)
