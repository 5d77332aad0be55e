"""What each camera costs on the CPU renderer: ms per env step of a task's crl env for each camera set.

    python benchmarks/camera_cost.py --task TwoRobotStackCube     # base camera; wrist-camera arms; + one wrist; + both
    python benchmarks/camera_cost.py --task StackCube --steps 100

Rows (one simulator process each, spawned, the rows alternated over ``--repeats`` so that machine noise
hits them alike; the median is reported):

- ``state``: no rendering at all (``obs_mode=state``): physics and control, the floor;
- ``base``: the task's default (``panda`` arms, the base camera);
- ``wrist arms, base read``: ``panda_wristcam`` arms, only the base camera read (ManiSkill renders every
  sensor of the scene, read or not);
- ``+ <wrist>``: the same with each wrist camera added to the policy's input, then all of them;
- ``+ <added>``: ``panda`` arms, the base camera and each static camera crl adds to the scene
  (``TaskSpec.added_cameras``, e.g. PegInsertionSide's ``hole_camera``).

Random actions, reset when an episode ends (a collector's loop), after 10 warm-up steps. Each row's
``min_per_100_episodes`` is 100 episodes at the task's episode limit (what a failing policy's
evaluation costs) at that rate. Rendering a demo frame costs about a step less its physics (the
``state`` row). Writes JSON and a markdown table (atomically).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from crl.io import with_extension, write_text_atomic  # noqa: E402


def camera_sets(task: str) -> list[dict]:
    """The rows measured for ``task``: see the module docstring."""
    from crl.envs import get_task

    spec = get_task(task)
    wrist_uids = ["panda_wristcam"] * spec.num_agents
    wrists = ([f"panda_wristcam-{i}-hand_camera" for i in range(spec.num_agents)] if spec.num_agents > 1
              else ["hand_camera"])
    rows = [{"name": "state", "obs_mode": "state", "robot_uids": None, "cameras": None},
            {"name": "base", "obs_mode": "rgb", "robot_uids": None, "cameras": list(spec.cameras)},
            {"name": "wrist arms, base read", "obs_mode": "rgb", "robot_uids": wrist_uids, "cameras": list(spec.cameras)}]
    rows += [{"name": f"+ {w}", "obs_mode": "rgb", "robot_uids": wrist_uids, "cameras": [*spec.cameras, w]} for w in wrists]
    if len(wrists) > 1:
        rows.append({"name": "+ every wrist", "obs_mode": "rgb", "robot_uids": wrist_uids, "cameras": [*spec.cameras, *wrists]})
    rows += [{"name": f"+ {c}", "obs_mode": "rgb", "robot_uids": None, "cameras": [*spec.cameras, c]} for c in spec.added_cameras]
    return rows


def _measure(task: str, row: dict, steps: int, image_size: int) -> dict:
    import warnings

    warnings.filterwarnings("ignore")
    import torch

    from crl.envs import make_env

    torch.manual_seed(0)
    env = make_env(task, obs_mode=row["obs_mode"], robot_uids=row["robot_uids"], cameras=row["cameras"], image_size=image_size)
    actions = torch.rand(steps + 10, *env.action_spec.shape) * 2 - 1
    env.set_seed(0)
    td = env.reset()
    for a in actions[:10]:  # warm-up: the renderer's first frames compile its pipelines
        _, td = env.step_and_maybe_reset(td.set("action", a))
    start = time.perf_counter()
    for a in actions[10:]:
        _, td = env.step_and_maybe_reset(td.set("action", a))
    elapsed = time.perf_counter() - start
    shapes = {k: list(v.shape) for k, v in td["observation", "image"].items()} if row["obs_mode"] == "rgb" else {}
    env.close()
    return {"ms_per_step": 1000 * elapsed / steps, "images": shapes}


def measure(task: str, row: dict, steps: int, image_size: int) -> dict:
    """One row in a fresh Python process (one simulator per process); its last stdout line is the JSON."""
    job = json.dumps({"task": task, "row": row, "steps": steps, "image_size": image_size})
    done = subprocess.run([sys.executable, __file__, "--worker", job], capture_output=True, text=True, cwd=ROOT)
    if done.returncode != 0:
        raise RuntimeError(f"measuring {row['name']!r} on {task} failed (exit {done.returncode}):\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def markdown(result: dict) -> str:
    lines = [f"{result['task']}: ms per env step at {result['image_size']} px, median of {result['repeats']} runs of "
             f"{result['steps']} steps ({result['cores']} cores); 100 episodes at the {result['max_episode_steps']}-step limit.",
             "", "| cameras | images read | ms / step | x base | min / 100 episodes |", "|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['name']} | {', '.join(r['images']) or '-'} | {r['ms_per_step']:.0f} | {r['x_base']:.1f} | "
                     f"{r['min_per_100_episodes']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="TwoRobotStackCube")
    parser.add_argument("--steps", type=int, default=100, help="timed steps per run, after 10 warm-up steps")
    parser.add_argument("--image-size", type=int, default=64, help="every camera's resolution (crl's default: 64)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="results stem or JSON path (.json and .md "
                        "beside each other); default benchmarks/results/camera_cost-<task>")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1:
        raise ValueError(f"--steps={args.steps} and --repeats={args.repeats} must be >= 1")
    from crl.envs import get_task

    spec = get_task(args.task)  # an unknown task fails here, naming the known ones
    out = with_extension(args.out or ROOT / "benchmarks" / "results" / f"camera_cost-{args.task}", ".json")
    md = with_extension(out, ".md")
    rows = camera_sets(args.task)
    runs: dict[str, list[dict]] = {r["name"]: [] for r in rows}
    for repeat in range(args.repeats):
        for row in rows:
            runs[row["name"]].append(measure(args.task, row, args.steps, args.image_size))
            print(f"[camera_cost] {repeat + 1}/{args.repeats} {row['name']}: {runs[row['name']][-1]['ms_per_step']:.0f} ms/step",
                  flush=True)
    base = statistics.median(r["ms_per_step"] for r in runs["base"])
    for row in rows:
        ms = statistics.median(r["ms_per_step"] for r in runs[row["name"]])
        row.update(ms_per_step=ms, ms_per_step_all=[round(r["ms_per_step"], 1) for r in runs[row["name"]]],
                   x_base=ms / base, min_per_100_episodes=100 * spec.max_episode_steps * ms / 1000 / 60,
                   images=list(runs[row["name"]][0]["images"]))
    result = {"task": args.task, "image_size": args.image_size, "steps": args.steps, "repeats": args.repeats,
              "cores": os.cpu_count(), "max_episode_steps": spec.max_episode_steps, "rows": rows,
              "command": "python benchmarks/camera_cost.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    print("\n" + markdown(result))
    write_text_atomic(out, json.dumps(result, indent=2))
    write_text_atomic(md, markdown(result))
    print(f"wrote {out} and {md}")
    return result


if __name__ == "__main__":
    if sys.argv[1:2] == ["--worker"]:
        job = json.loads(sys.argv[2])
        print(json.dumps(_measure(job["task"], job["row"], job["steps"], job["image_size"])))
    else:
        main()
