"""The scripted experts on held-out seeds: success from reset and when they take over from a random policy.

For each task and each take-over point t (default 0, 20, 40): seeds 1,000,000 + i, t uniformly
random actions in [-1, 1], then the expert until success or the task's episode limit (the random
steps count against it). Success is counted once per episode, after the take-over. Also reports
the expert's episode length, simulated seconds per episode (render-free) and, from
``expert_demos``, seconds per recorded demo. Runs the (task, t) jobs in ``--procs`` processes.

    python benchmarks/expert.py [--tasks PickCube StackCube PushCube PegInsertionSide] [--episodes 100] [--takeover 0 20 40]
                                [--output outputs/benchmarks/expert.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from crl.evaluation import EVAL_SEED_BASE  # noqa: E402
from crl.io import write_text_atomic  # noqa: E402


def takeover_job(job: tuple[str, int, int]) -> dict:
    import warnings

    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    from crl import keys
    from crl.envs import ManiSkillEnv
    from crl.experts import make_expert

    task, takeover, episodes = job
    env = ManiSkillEnv(task, obs_mode="state")
    expert, generator = make_expert(env.task.env_id), torch.Generator().manual_seed(takeover)
    limit = env.task.max_episode_steps
    successes, expert_steps, start = [], [], time.perf_counter()
    for seed in range(EVAL_SEED_BASE, EVAL_SEED_BASE + episodes):
        env.set_seed(seed)
        td, solved = env.reset(), False
        for t in range(limit):
            random = t < takeover
            action = torch.rand(env.action_spec.shape, generator=generator) * 2 - 1 if random else expert(env._env)
            td = env.step(td.set(keys.ACTION_KEY, action))["next"]
            if not random and td[keys.SUCCESS_KEY].item():
                solved = True
                break
        successes.append(solved)
        if solved:
            expert_steps.append(t + 1 - takeover)
    env.close()
    return {"task": task, "takeover": takeover, "episodes": episodes, "success_rate": sum(successes) / episodes,
            "failed_seeds": [EVAL_SEED_BASE + i for i, s in enumerate(successes) if not s],
            "mean_expert_steps": sum(expert_steps) / max(len(expert_steps), 1),
            "s_per_episode": (time.perf_counter() - start) / episodes}


def demo_cost(task: str, demos: int, procs: int) -> float:
    from crl.data.demos import expert_demos
    from crl.envs import get_task

    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        expert_demos(get_task(task), demos, Path(tmp), num_procs=procs)
        return (time.perf_counter() - start) / demos


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["PickCube", "StackCube", "PushCube", "PegInsertionSide"])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--takeover", type=int, nargs="+", default=[0, 20, 40])
    parser.add_argument("--demos", type=int, default=50, help="demos recorded to time seconds per demo (0: skip)")
    parser.add_argument("--procs", type=int, default=2)
    parser.add_argument("--output", default="outputs/benchmarks/expert.json")
    args = parser.parse_args()
    if args.episodes < 1 or any(t < 0 for t in args.takeover):
        parser.error(f"--episodes={args.episodes} must be >= 1 and --takeover={args.takeover} non-negative")

    jobs = [(task, t, args.episodes) for task in args.tasks for t in args.takeover]
    with mp.get_context("spawn").Pool(args.procs) as pool:
        rows = pool.map(takeover_job, jobs)
    costs = {task: demo_cost(task, args.demos, args.procs) for task in args.tasks} if args.demos else {}
    print(f"{'task':<16} {'take-over':>9} {'success':>8} {'expert steps':>12} {'s/episode':>9} {'s/demo':>7}")
    for row in rows:
        row["s_per_demo"] = costs.get(row["task"])
        demo = f"{row['s_per_demo']:.3f}" if row["s_per_demo"] is not None and row["takeover"] == 0 else ""
        print(f"{row['task']:<16} {row['takeover']:>9} {row['success_rate']:>8.0%} {row['mean_expert_steps']:>12.1f} "
              f"{row['s_per_episode']:>9.3f} {demo:>7}")
    result = {"episodes": args.episodes, "first_seed": EVAL_SEED_BASE, "procs": args.procs, "demos_timed": args.demos,
              "random_takeover": "uniform actions in [-1, 1] for the first t steps", "rows": rows}
    write_text_atomic(args.output, json.dumps(result, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
