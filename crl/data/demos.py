"""Demonstrations from ManiSkill's own tools: its motion planner and its trajectory converter.

Two steps, both ManiSkill's command-line tools run as subprocesses (with this project's Vulkan
driver in their environment):

1. ``mani_skill.examples.motionplanning.panda.run``: mplib motion-planned solutions, successful
   episodes only, recorded as ``pd_joint_pos`` actions plus the simulator state of every step.
2. ``mani_skill.trajectory.replay_trajectory``: replays them into the task's control mode (here
   ``pd_ee_delta_pos``), recording ``state_dict`` observations (the proprio entries the crl env
   reads) and the simulator states. No frame is rendered here: rendering every step is the cost
   of RGB demos on a CPU (~3.3 s per demo); :mod:`crl.data.dataset` renders only the frames
   training samples, from the recorded states.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

from crl.envs.tasks import TaskSpec
from crl.envs.vulkan import configure_vulkan

__all__ = ["MOTION_PLANNED_TASKS", "plan_demos", "convert_demos", "demo_seeds"]

#: ManiSkill ships motion-planning solutions for these (no two-robot task has one).
MOTION_PLANNED_TASKS = ("PickCube-v1", "StackCube-v1", "PushCube-v1", "PegInsertionSide-v1")


def _run(cmd: list[str], what: str) -> None:
    configure_vulkan()  # sets VK_ICD_FILENAMES / LD_LIBRARY_PATH, which the subprocess inherits
    print(f"[crl.data] {what}: {' '.join(cmd[1:])}", flush=True)
    result = subprocess.run(cmd, env=os.environ.copy())
    if result.returncode != 0:
        raise RuntimeError(f"{what} failed (exit code {result.returncode}): {' '.join(cmd)}")


def plan_demos(task: TaskSpec, num_demos: int, out_dir: Path, num_procs: int = 2) -> Path:
    """Motion-plan ``num_demos`` successful demos of ``task``; returns the ``.h5`` path.

    ManiSkill's planner splits the episodes over ``num_procs`` processes, each counting seeds up
    from its own start, so processes can revisit a seed after failures: a few extra episodes
    are planned and :func:`demo_seeds` keeps the first unique ones.
    """
    if task.env_id not in MOTION_PLANNED_TASKS:
        raise ValueError(
            f"ManiSkill has no motion-planning solution for {task.env_id}; those with one: {MOTION_PLANNED_TASKS}. "
            "Point data.demo_path at your own ManiSkill .h5 trajectories instead"
        )
    if num_demos < 1:
        raise ValueError(f"num_demos={num_demos} must be >= 1")
    num_procs = max(1, min(num_procs, num_demos))
    wanted = num_demos + max(2, math.ceil(0.05 * num_demos))
    wanted = num_procs * math.ceil(wanted / num_procs)
    cmd = [
        sys.executable, "-m", "mani_skill.examples.motionplanning.panda.run",
        "-e", task.env_id, "-n", str(wanted), "--only-count-success", "-b", "cpu",
        "--record-dir", str(out_dir), "--traj-name", "demos", "--num-procs", str(num_procs),
    ]
    _run(cmd, f"motion planning {wanted} {task.env_id} demos")
    path = out_dir / task.env_id / "motionplanning" / "demos.h5"
    if not path.is_file():
        raise RuntimeError(f"the motion planner wrote no {path}")
    return path


def convert_demos(traj_path: Path, control_mode: str, num_procs: int = 2) -> Path:
    """Replay ``traj_path`` into ``control_mode`` with state_dict observations; returns the new ``.h5``."""
    traj_path = Path(traj_path)
    cmd = [
        sys.executable, "-m", "mani_skill.trajectory.replay_trajectory",
        "--traj-path", str(traj_path), "-b", "physx_cpu", "-c", control_mode, "-o", "state_dict",
        "--save-traj", "-n", str(num_procs),
    ]
    _run(cmd, f"converting demos to {control_mode}")
    out = traj_path.with_name(f"{traj_path.stem}.state_dict.{control_mode}.physx_cpu.h5")
    if not out.is_file():
        raise RuntimeError(f"replay_trajectory wrote no {out}")
    return out


def demo_seeds(traj_path: Path) -> dict[str, int]:
    """``{"traj_<i>": episode_seed}`` of the successful episodes in a ManiSkill trajectory file."""
    meta = json.loads(Path(traj_path).with_suffix(".json").read_text())
    return {f"traj_{ep['episode_id']}": int(ep["episode_seed"]) for ep in meta["episodes"] if ep.get("success", True)}
