"""Does correction beat more behaviour cloning, and do compressed tokens correct as well as frames?

    python benchmarks/correction.py --env StackCube                        # BC, DAgger (tokens, images), BC continued, BC alone for as long
    python benchmarks/correction.py --env StackCube --arms tokens images   # some arms (split the benchmark over invocations)
    python benchmarks/correction.py --env PickCube --bc runs/bc/PickCube-stc_src-seed0 --rounds 2
    python benchmarks/correction.py --env StackCube --rounds 4 --bc runs/bc/StackCube-stc_src-seed0 \
        --corrected runs/correct/StackCube-stc_src-seed0 --arms bc images bc_longer   # a correct.py run from nothing, read

The arms, every one evaluated on the same held-out seeds (``eval.episodes`` from ``eval.seed``, the
demos' seeds excluded), success once per episode:

- ``bc``: ``scripts/bc.py env=<env>`` (its default run; ``--bc DIR`` reads or resumes that run instead),
  always read or made: every other arm starts from it;
- ``tokens`` / ``images``: ``scripts/correct.py env=<env> init=<the bc run> replay=<mode> correct.rounds=R``;
  ``--corrected DIR`` reads a finished ``scripts/correct.py`` run as its replay mode's arm instead (e.g. one made
  from nothing, whose BC stage is ``--bc``), checked to have corrected that BC run with this budget;
- ``bc_continued``: the same rounds with ``correct.frames_per_round=0`` and ``replay=images``: the BC
  checkpoint trained as many steps on the demos alone, at the correction's rate and schedule, evaluated as
  often. The correction arms' baseline: continuing from BC's final iterate can lose ground by itself
  (StackCube: 65% -> 53% after 1,000 such steps), and that is not correction's doing;
- ``self_imitation``: the same rounds with ``correct.labels=self correct.beta=0``: the policy collects alone, without
  the expert, and trains on the demos plus its own successful episodes (each step's target the chunk it executed):
  filtered self-imitation, which asks whether the expert's labels or merely more on-policy successes help;
- ``bc_longer``: behaviour cloning alone given the same total wall time as the slower correction arm: a
  fresh ``scripts/bc.py`` run (same demos, same schedule shape) of ``steps + correction time x the BC
  run's training steps/s`` steps, where the correction time is its rounds' measured collection and
  evaluation plus its training steps at its median logged rate (a quiet machine's time: another job on
  the cores for a while, or a pause, does not enlarge it). It is sized from the correction arms, so it runs last;
- ``finetune``: ``scripts/finetune.py env=<env> init=<the bc run> finetune.env_steps=N`` (``--finetune-steps``;
  the residual SAC on the frozen BC policy, crl.finetune), read if it finished; ``--finetuned DIR`` reads a
  finished run of that BC policy instead. Its split is collection / updates / validation + evaluation.

Each arm lives in ``<runs>/<env>-<budget hash>/<arm>`` (the hash names the rounds, frames and steps per
round, seed and the BC run), is read if it finished (``results.json``) and resumed by its script if it
was interrupted, so rerunning the same command continues. Writes ``<out>.json`` and ``<out>.md``
(atomically) after every arm, and copies each arm's curve beside them (``<out>-<arm>-curve.png`` for a
correction run's rounds, ``<out>-<arm>-training_curve.png`` for a BC run's, ``<out>-<arm>-finetune_curve.png``
for a fine-tuning run's); ``<out>.png`` plots every arm's held-out success against the wall minutes it added
to the BC run, with the fine-tuning run's validation curve and the correction rounds on the same axes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from crl.io import with_extension, write_text_atomic  # noqa: E402

ARMS = ("bc", "tokens", "images", "bc_continued", "self_imitation", "bc_longer", "finetune")


def budget_key(args, bc_run: Path) -> str:
    fields = {"env": args.env, "rounds": args.rounds, "frames": args.frames_per_round, "steps": args.steps_per_round,
              "seed": args.seed, "bc": str(bc_run.resolve()), "set": args.set,
              "round_episodes": args.round_episodes}
    return hashlib.sha1(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:8]


def run_script(script: str, overrides: list[str], results: Path, name: str) -> dict:
    """``results`` if the run finished earlier, else the script trains (or resumes) and evaluates."""
    if results.is_file():
        print(f"[correction] {name}: finished earlier, reading {results}", flush=True)
        return json.loads(results.read_text())
    print(f"[correction] {name}: python scripts/{script} {' '.join(overrides)}", flush=True)
    done = subprocess.run([sys.executable, str(ROOT / "scripts" / script), *overrides], cwd=ROOT)
    if done.returncode != 0:
        raise SystemExit(f"[correction] {name} failed (exit {done.returncode}); rerun the same command to resume it")
    return json.loads(results.read_text())


def training_rate(results: dict) -> float:
    """A run's training steps per second: the median of the rates it logged every ``train.log_every``
    steps (a BC run's ``history.csv``, a correction run's CSV logger), robust to a resume (``wall_s``
    counts the last session only), to a pause and to another job sharing the cores for a while;
    evaluations are not in it."""
    import csv
    import statistics

    run = Path(results["checkpoint"]).parents[1]
    if (run / "history.csv").is_file():
        with open(run / "history.csv") as f:
            rates = [float(row["steps_per_s"]) for row in csv.DictReader(f) if row.get("steps_per_s")]
    else:
        rates = [float(line.split(",")[1]) for path in sorted(run.glob("csv/*/scalars/steps_per_s.csv"))
                 for line in path.read_text().split()]
    if not rates:
        raise FileNotFoundError(f"{run} has no logged training rate (history.csv or csv/*/scalars/steps_per_s.csv)")
    return statistics.median(rates)


def correction_wall_s(results: dict) -> float:
    """The correction phase's wall time over every session of the run (DAgger keeps it cumulative
    across resumes; ``wall_s.correct`` counts the last session only)."""
    return results["rounds"][-1]["wall_s"] if results["rounds"] else results["wall_s"]["correct"]


def correction_budget_s(results: dict) -> float:
    """What the correction phase costs on a quiet machine: every round's collection and evaluation
    as measured, and its training steps at the run's median logged rate (so minutes in which
    another job shared the cores, or the run was paused, do not enlarge ``bc_longer``)."""
    rounds = results["rounds"]
    if not rounds:
        return results["wall_s"]["correct"]
    measured = sum(r.get("collect_s", 0.0) + r.get("eval_s", 0.0) for r in rounds)
    try:
        return measured + rounds[-1]["step"] / training_rate(results)
    except FileNotFoundError:  # fewer steps than train.log_every: no rate logged, the training as measured
        return measured + sum(r.get("train_s", 0.0) for r in rounds)


def summarise(arm: str, results: dict) -> dict:
    wall = results["wall_s"]
    row = {"arm": arm, "success_rate": results["success_rate"], "success": results["success"], "episodes": results["episodes"],
           "subgoal_rates": results["subgoal_rates"], "eval_seeds": results["eval_seeds"],
           "mean_episode_length": results["mean_episode_length"], "wall_s": wall, "checkpoint": results["checkpoint"]}
    if "validation" in results:  # a fine-tuning arm: its env steps, its validation curve
        row.update(algo=results["algo"], env_steps=results["env_steps"], updates=results["updates"],
                   env_steps_per_s=results.get("env_steps_per_s"), validation=results["validation"],
                   added_wall_s=wall["total"] - wall.get("bc", 0.0) - wall.get("eval", 0.0), steps=results["updates"])
    elif "rounds" in results:  # a correction arm: its rounds, its buffer
        row.update(replay=results["replay"], correction_wall_s=correction_wall_s(results),
                   correction_budget_s=correction_budget_s(results), rounds=[{k: r.get(k) for k in ("round", "success_rate", "buffer_corrections",
                                                                           "expert_share", "collect_s", "train_s", "eval_s", "wall_s")}
                                                     for r in results["rounds"]],
                   correction_rows=results["correction_rows"], bytes_per_row=results["bytes_per_row"],
                   steps=results["rounds"][-1]["step"] if results["rounds"] else None)
    else:
        row.update(steps=results["steps"], train_steps_per_s=training_rate(results))
    return row


def markdown(rows: list[dict], budget: str) -> str:
    bc_steps = next((r["steps"] for r in rows if r["arm"] == "bc"), None)
    lines = [f"Budget: {budget}.", "", "| arm | held-out success | subgoals | training steps (BC + correction) | wall time (min) |",
             "|---|---|---|---|---|"]
    for r in rows:
        subgoals = ", ".join(f"{k} {100 * v:.0f}%" for k, v in r["subgoal_rates"].items() if k != "success")
        wall = r["wall_s"]
        if "validation" in r:
            split = (f"collect {wall['collect'] / 60:.1f} + update {wall['update'] / 60:.1f} + validation "
                     f"{wall['validation'] / 60:.1f} + eval {wall['eval'] / 60:.1f}")
            steps = f"{bc_steps} + {r['updates']} updates ({r['env_steps']} env steps)"
        elif "rounds" in r:
            split = (f"correction {r['correction_wall_s'] / 60:.1f} (on a quiet machine {r['correction_budget_s'] / 60:.1f}) "
                     f"+ eval {wall['eval'] / 60:.1f}")
            steps = f"{bc_steps} + {r['steps']}"
        else:
            split, steps = f"data {wall['data'] / 60:.1f} + train {wall['train'] / 60:.1f} + eval {wall['eval'] / 60:.1f}", str(r["steps"])
        lines.append(f"| {r['arm']} | {100 * r['success_rate']:.0f}% ({r['episodes']} episodes) | {subgoals} | {steps} | {split} |")
    return "\n".join(lines) + "\n"


def copy_curves(results: dict, out_path: Path, arm: str) -> list[Path]:
    """The arm's curves beside the results, named for it: ``<out>-<arm>-curve.png`` (a correction
    run's rounds) and ``<out>-<arm>-training_curve.png`` (a BC run's), each copied atomically."""
    run, copied = Path(results["checkpoint"]).parents[1], []  # <run>/last/policy
    for name, suffix in (("correction_curve.png", "curve"), ("training_curve.png", "training_curve"),
                         ("finetune_curve.png", "finetune_curve")):
        if (run / name).is_file():
            target = with_extension(out_path, f"-{arm}-{suffix}.png")
            staging = target.with_name(f".{target.name}.tmp")
            shutil.copyfile(run / name, staging)
            os.replace(staging, target)
            copied.append(target)
    return copied


def added_wall_s(row: dict, bc: dict | None) -> float:
    """Wall seconds an arm added to the BC run it started from (the figure's x): a correction arm's
    correction phase, a fine-tuning arm's collection + updates + validations, ``bc_longer``'s extra
    steps at its own rate; the BC run itself 0."""
    if "correction_wall_s" in row:
        return row["correction_wall_s"]
    if "added_wall_s" in row:
        return row["added_wall_s"]
    if row["arm"].startswith("bc_longer") and bc is not None:
        return (row["steps"] - bc["steps"]) / row["train_steps_per_s"]
    return 0.0


def plot(rows: list[dict], path: Path, budget: str) -> Path:
    """Held-out success of every arm against the wall minutes it added to the BC run; the fine-tuning
    run's validation curve (its own seeds) and the correction rounds' figures on the same axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from crl.io import save_figure

    bc = next((r for r in rows if r["arm"] == "bc"), None)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, r in enumerate(rows):
        colour = f"C{i}"
        if r.get("validation"):
            curve = [p for p in r["validation"] if p.get("wall_s") is not None]
            ax.plot([p["wall_s"] / 60 for p in curve], [100 * p["success_rate"] for p in curve], "--", color=colour, alpha=0.6,
                    label=f"{r['arm']}: validation")
        if r.get("rounds"):
            ax.plot([x["wall_s"] / 60 for x in r["rounds"]], [100 * x["success_rate"] for x in r["rounds"]], ":", color=colour, alpha=0.6)
        ax.scatter([added_wall_s(r, bc) / 60], [100 * r["success_rate"]], color=colour, s=60, zorder=3,
                   label=f"{r['arm']}: {100 * r['success_rate']:.0f}% held-out")
    ax.set_xlabel("wall minutes added to the BC run")
    ax.set_ylabel("success (%)")
    ax.set_ylim(-2, 102)
    ax.set_title(budget, fontsize=7, wrap=True)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return save_figure(fig, path)


def read_corrected(args, bc_run: Path, parser) -> dict:
    """``--corrected``'s results, refused unless that run corrected ``bc_run`` with this budget: the other
    arms (``bc_longer`` above all, sized from it) are compared with it."""
    from crl.pipeline import resolve_policy_dir

    path = args.corrected / "results.json"
    if not path.is_file():
        parser.error(f"--corrected {args.corrected}: no results.json (not a finished scripts/correct.py run)")
    results = json.loads(path.read_text())
    correct, expected = results["config"]["correct"], {"rounds": args.rounds, "frames_per_round": args.frames_per_round,
                                                        "steps_per_round": args.steps_per_round, "eval_episodes": args.round_episodes}
    found = {"task": results["task"], "seed": results["config"]["seed"], "init": str(Path(results["init"]).resolve()),
             **{k: correct[k] for k in expected}}
    try:
        bc_policy = resolve_policy_dir(bc_run)
    except FileNotFoundError as error:
        parser.error(f"--corrected needs its BC run as --bc: {error}")
    wanted = {"task": args.env, "seed": args.seed, "init": str(bc_policy.resolve()), **expected}
    differ = {k: (found[k], wanted[k]) for k in wanted if found[k] != wanted[k]}
    if differ:
        parser.error(f"--corrected {args.corrected} differs from this budget (found, expected): {differ}")
    if results["replay"] not in ("tokens", "images"):
        parser.error(f"--corrected {args.corrected} has replay={results['replay']!r}; expected tokens or images")
    return results


def read_finetuned(run: Path, bc_run: Path, parser) -> dict:
    """``--finetuned``'s results, refused unless that run fine-tuned ``bc_run``'s policy."""
    from crl.pipeline import resolve_policy_dir

    path = run / "results.json"
    if not path.is_file():
        parser.error(f"--finetuned {run}: no results.json (not a finished scripts/finetune.py run)")
    results = json.loads(path.read_text())
    if Path(results["init"]).resolve() != resolve_policy_dir(bc_run).resolve():
        parser.error(f"--finetuned {run} fine-tuned {results['init']}, not the BC run {bc_run}")
    return results


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="StackCube", help="a task with an expert (PickCube, StackCube, PushCube, the two-arm tasks)")
    parser.add_argument("--arms", nargs="+", default=list(ARMS), help=f"some of {list(ARMS)}")
    parser.add_argument("--bc", type=Path, default=None, help="the BC run to correct (default: runs/bc/<env>-stc_src-seed<seed>)")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--frames-per-round", type=int, default=1000)
    parser.add_argument("--steps-per-round", type=int, default=1000)
    parser.add_argument("--round-episodes", type=int, default=20, help="held-out episodes after each round (correct.eval_episodes)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="Hydra overrides given to every script (e.g. eval.episodes=50; part of the budget's hash)")
    parser.add_argument("--corrected", type=Path, default=None,
                        help="a finished scripts/correct.py run read as its replay mode's arm (it must have corrected --bc with this budget)")
    parser.add_argument("--finetune-steps", type=int, default=80_000, help="the finetune arm's env steps (finetune.env_steps)")
    parser.add_argument("--finetuned", type=Path, default=None,
                        help="a finished scripts/finetune.py run read as the finetune arm (it must have fine-tuned --bc)")
    parser.add_argument("--runs", type=Path, default=ROOT / "runs" / "correction")
    parser.add_argument("--out", type=Path, default=None, help="default: benchmarks/results/correction-<env>")
    args = parser.parse_args(argv)

    from crl.envs import get_task

    get_task(args.env)  # an unknown task fails here, naming the known ones
    unknown = [a for a in args.arms if a not in ARMS]
    if unknown:
        parser.error(f"--arms {unknown}: expected some of {list(ARMS)}")
    for name in ("rounds", "frames_per_round", "steps_per_round", "finetune_steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')}={getattr(args, name)} must be >= 1")
    bc_run = (args.bc or ROOT / "runs" / "bc" / f"{args.env}-stc_src-seed{args.seed}").resolve()
    runs = args.runs / f"{args.env}-{budget_key(args, bc_run)}"
    out_path = args.out or ROOT / "benchmarks" / "results" / f"correction-{args.env}"
    budget = (f"{args.env}: BC from {bc_run}, then {args.rounds} DAgger round(s) of {args.frames_per_round} labelled steps and "
              f"{args.steps_per_round} training steps each, seed {args.seed}")
    common = [f"env={args.env}", f"seed={args.seed}", "logger.backend=csv", *args.set]
    out, arms = {"budget": budget, "env": args.env, "rows": []}, {}

    def record(arm: str, results: dict) -> None:
        arms[arm] = results
        out["rows"].append(summarise(arm, results))
        out_path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(with_extension(out_path, ".json"), json.dumps(out, indent=2))
        write_text_atomic(with_extension(out_path, ".md"), markdown(out["rows"], budget))
        copy_curves(results, out_path, arm)
        plot(out["rows"], with_extension(out_path, ".png"), budget)

    # checked before the BC arm is read or made: a run read as an arm must have corrected that BC run
    corrected = read_corrected(args, bc_run, parser) if args.corrected else None
    # the BC run is every other arm's starting point (and bc_longer's yardstick): always read or made
    record("bc", run_script("bc.py", [*common, f"checkpoint_dir={bc_run}"], bc_run / "results.json", "bc"))
    # an arm finished in an earlier invocation is read too (bc_longer matches the correction arms)
    for arm, mode, frames, extra in (("tokens", "tokens", args.frames_per_round, []), ("images", "images", args.frames_per_round, []),
                                     ("bc_continued", "images", 0, []),
                                     ("self_imitation", "images", args.frames_per_round, ["correct.labels=self", "correct.beta=0"])):
        if corrected is not None and corrected["replay"] == arm:
            print(f"[correction] {arm}: read from {args.corrected}", flush=True)
            record(arm, corrected)
            continue
        run = runs / arm
        if arm in args.arms or (run / "results.json").is_file():
            record(arm, run_script("correct.py", [*common, f"init={bc_run}", f"replay={mode}", f"correct.rounds={args.rounds}",
                                                  f"correct.frames_per_round={frames}",
                                                  f"correct.steps_per_round={args.steps_per_round}",
                                                  f"correct.eval_episodes={args.round_episodes}", f"checkpoint_dir={run}", *extra],
                                   run / "results.json", arm))
    if "bc_longer" in args.arms:
        corrected = [arms[m] for m in ("tokens", "images") if m in arms]
        if not corrected:
            parser.error("--arms bc_longer needs a correction arm to match (tokens or images, run now or earlier)")
        extra_s = max(correction_budget_s(r) for r in corrected)  # the slower correction phase
        steps = arms["bc"]["steps"] + round(extra_s * training_rate(arms["bc"]))
        run = runs / f"bc_longer-{steps}"
        record("bc_longer", run_script("bc.py", [*common, f"train.steps={steps}", f"checkpoint_dir={run}"], run / "results.json",
                                       f"bc_longer ({steps} steps: the BC run's plus {extra_s / 60:.1f} min at its rate)"))
    if args.finetuned is not None or "finetune" in args.arms:
        run = args.finetuned or runs / f"finetune-{args.finetune_steps}"
        if args.finetuned is not None:
            read_finetuned(args.finetuned, bc_run, parser)
        record("finetune", run_script("finetune.py", [*common, f"init={bc_run}", f"finetune.env_steps={args.finetune_steps}",
                                                      f"checkpoint_dir={run}"], run / "results.json", "finetune"))
    print(markdown(out["rows"], budget))
    print(f"wrote {with_extension(out_path, '.json')} and {with_extension(out_path, '.md')}")
    return out


if __name__ == "__main__":
    main()
