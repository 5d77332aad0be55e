"""Demonstrations: from ManiSkill's own tools (motion planner + converter) or from crl's scripted experts.

The motion planner (``data.source=planner``) takes two steps, both ManiSkill's command-line tools
run as subprocesses (with this project's Vulkan driver in their environment):

1. ``mani_skill.examples.motionplanning.panda.run``: mplib motion-planned solutions, successful
   episodes only, recorded as ``pd_joint_pos`` actions plus the simulator state of every step.
2. ``mani_skill.trajectory.replay_trajectory``: replays them into the task's control mode (here
   ``pd_ee_delta_pos``), recording ``state_dict`` observations (the proprio entries the crl env
   reads) and the simulator states. No frame is rendered here: rendering every step is the cost
   of RGB demos on a CPU (~3.3 s per demo); :mod:`crl.data.dataset` renders only the frames
   training samples, from the recorded states.

The scripted experts (``data.source=expert``, :mod:`crl.experts`) act directly in the control
mode, so there is nothing to convert: :func:`expert_demos` runs them in render-free simulators
(spawned processes, one each) recorded by ManiSkill's ``RecordEpisode`` and merges the parts with
ManiSkill's ``merge_trajectories``, into the same trajectory format the converter writes.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

from tqdm import tqdm

from crl.envs.tasks import TaskSpec
from crl.envs.vulkan import configure_vulkan
from crl.io import spawn_pool

__all__ = ["MOTION_PLANNED_TASKS", "DEMO_SOURCES", "plan_demos", "convert_demos", "expert_demos", "expert_seed_limit", "demo_seeds",
           "execution_noise", "execution_detour"]

#: ManiSkill ships motion-planning solutions for these (no two-robot task has one).
MOTION_PLANNED_TASKS = ("PickCube-v1", "StackCube-v1", "PushCube-v1", "PegInsertionSide-v1")
#: ``data.source`` values: ManiSkill's motion planner, or crl's scripted expert (:mod:`crl.experts`)
DEMO_SOURCES = ("planner", "expert")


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


#: seeds per worker job of :func:`expert_demos` (one progress update each)
SEEDS_PER_JOB = 20
#: :func:`expert_demos` gives up once it has solved fewer than this share of the seeds it tried
GIVE_UP_SHARE = 0.5


def expert_seed_limit(num_demos: int) -> int:
    """How many seeds from its first :func:`expert_demos` can try for ``num_demos`` demos without giving
    up: its last pass starts with at most ``(num_demos - w) / GIVE_UP_SHARE`` tried and adds
    ``w + max(2, ceil(0.05 w))`` for the ``w`` demos still wanted, at most this for a share <= 0.5."""
    return int(num_demos / GIVE_UP_SHARE) + 1


def expert_demos(task: TaskSpec, num_demos: int, out_dir: Path, num_procs: int = 2, first_seed: int = 0,
                 noise: float = 0.0, noise_steps: int | None = 20, detour: int = 0) -> Path:
    """Record ``num_demos`` successful episodes of the task's scripted expert; returns the ``.h5`` path.

    Seeds count up from ``first_seed``; an episode the expert fails is dropped and the next seed
    tried, so the kept demos are the first ``num_demos`` seeds it solves. The file holds
    ``state_dict`` observations, the actions in ``task.control_mode`` and every step's simulator
    state, as ManiSkill's converter writes them (so the renderer reads either).

    ``noise`` > 0 is DART (Laskey et al., 2017, "DART: Noise Injection for Robust Imitation
    Learning"): the env executes the expert's action plus Gaussian noise of that standard
    deviation (in the normalised action units, on every entry but the grippers', clipped to
    [-1, 1]; drawn from the episode's seed), while the file records the expert's own action. The
    demos then visit states off the expert's path, labelled with what the expert does there.
    Only the first ``noise_steps`` steps of an episode are noised (the approach; ``None``: all): an arm
    moved by noise is never still, and PickCube's success needs the robot static at the goal (measured:
    noise 0.3 on every step, 1 of 4 PickCube seeds solved).

    ``detour`` > 0 (scenes with distractors: the colour suite): the first ``k`` steps (``k`` uniform
    in ``0..detour``, from the seed) reach toward a cube the task does not name, the file recording
    the expert's own action at each of those states (:func:`execution_detour`); then the expert
    acts. In the clean demos the arm's own heading tells which cube it goes to after a few steps,
    so only the first frames need the instruction; after a detour, the instruction alone does.
    """

    from mani_skill.trajectory.merge_trajectory import merge_trajectories

    from crl.experts import check_expert

    check_expert(task.env_id, task.control_mode)
    if num_demos < 1:
        raise ValueError(f"num_demos={num_demos} must be >= 1")
    if not noise >= 0:
        raise ValueError(f"data.expert_noise={noise} must be >= 0 (a standard deviation in normalised action units)")
    if detour < 0:
        raise ValueError(f"data.expert_detour={detour} must be >= 0 (steps toward another cube before the expert acts)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    num_procs = max(1, min(num_procs, num_demos))
    parts, solved, next_seed, named = [], [], first_seed, 0
    with spawn_pool(num_procs) as pool:
        while len(solved) < num_demos:  # a few seeds more than needed; another pass if the expert failed more
            wanted = num_demos - len(solved)
            count = wanted + max(2, math.ceil(0.05 * wanted))
            # jobs of ~SEEDS_PER_JOB seeds, so the progress bar moves (PegInsertionSide: ~4 s per seed; each job makes its env, ~1 s)
            num_jobs = max(num_procs, math.ceil(count / SEEDS_PER_JOB))
            bounds = [next_seed + round(i * count / num_jobs) for i in range(num_jobs + 1)]
            jobs = [(task, list(range(a, b)), str(out_dir), f"part{named + i}", noise, noise_steps, detour)
                    for i, (a, b) in enumerate(zip(bounds, bounds[1:]))]
            named += len(jobs)
            print(f"[crl.data] expert demos: seeds {next_seed}..{next_seed + count - 1} of {task.env_id} "
                  f"in {num_procs} processes", flush=True)
            with tqdm(total=count, desc=f"{task.env_id} expert episodes", unit="seed") as bar:
                for (path, kept), job in zip(pool.imap(_record_expert, jobs), jobs):  # in seed order
                    if kept:  # a job whose every episode failed recorded none
                        parts.append(path)
                    solved += kept
                    bar.update(len(job[1]))
                    bar.set_postfix(solved=len(solved))
            next_seed += count
            if len(solved) < GIVE_UP_SHARE * (next_seed - first_seed):
                raise RuntimeError(f"the {task.env_id} expert solved only {len(solved)} of {next_seed - first_seed} seeds")
    merged = out_dir / "demos.h5"
    merge_trajectories(str(merged), [str(p) for p in parts])
    return merged


def execution_noise(env, std: float, num_agents: int = 1, steps: int | None = None):
    """``env`` executing each action plus N(0, std^2) noise on every entry but each arm's last (its
    gripper), clipped to [-1, 1], for the first ``steps`` steps of each episode (``None``: all); a
    wrapper outside it (``RecordEpisode``) sees the action as given. ``.generator`` draws the noise
    (seed it per episode)."""
    import gymnasium as gym
    import torch

    class _ExecutionNoise(gym.ActionWrapper):
        def __init__(self):
            super().__init__(env)
            self.generator, self.t = torch.Generator(), 0

        def reset(self, **kwargs):
            self.t = 0
            return super().reset(**kwargs)

        def action(self, action):
            action = torch.as_tensor(action, dtype=torch.float32)
            self.t += 1
            if steps is not None and self.t > steps:
                return action
            arm = torch.ones(action.shape[-1])
            arm[action.shape[-1] // num_agents - 1 :: action.shape[-1] // num_agents] = 0.0  # each arm's gripper entry
            return (action + std * arm * torch.randn(action.shape, generator=self.generator)).clamp(-1.0, 1.0)

    return _ExecutionNoise()


def execution_detour(env, max_steps: int):
    """``env`` executing, for the first ``k`` steps of each episode, a reach toward a cube the task
    does not name instead of the action given (``k`` uniform in ``0..max_steps`` and the cube among
    the others, both drawn by ``.generator`` at reset: seed it per episode); a wrapper outside it
    (``RecordEpisode``) sees the action as given. For scenes with distractors (the colour suite's
    ``_others()``): the expert then labels states on the way to the wrong cube, where only the
    instruction says which way to go, and recovers from them."""
    import gymnasium as gym
    import torch

    from crl.experts.panda import PandaExpert

    if max_steps < 0:
        raise ValueError(f"data.expert_detour={max_steps} must be >= 0 (steps toward another cube before the expert acts)")
    if not hasattr(env.unwrapped, "_others"):
        raise ValueError(f"data.expert_detour needs a scene with cubes the task does not name (the colour suite's tasks), "
                         f"not {env.unwrapped.spec.id if env.unwrapped.spec else type(env.unwrapped).__name__}")
    reach = PandaExpert()

    class _Detour(gym.ActionWrapper):
        def __init__(self):
            super().__init__(env)
            self.generator, self.t, self.steps, self.decoy = torch.Generator(), 0, 0, None

        def reset(self, **kwargs):
            out = super().reset(**kwargs)
            others = self.env.unwrapped._others()
            self.t = 0
            self.steps = int(torch.randint(0, max_steps + 1, (1,), generator=self.generator))
            self.decoy = others[int(torch.randint(len(others), (1,), generator=self.generator))]
            return out

        def action(self, action):
            self.t += 1
            return reach.hover_over(self.env.unwrapped, self.decoy) if self.t <= self.steps else action

    return _Detour()


def _record_expert(job: tuple) -> tuple[Path, list[int]]:
    """In a spawned worker: the expert on ``seeds``, successful episodes recorded to ``<out_dir>/<name>.h5``."""
    import warnings

    warnings.filterwarnings("ignore")
    task, seeds, out_dir, name, noise, noise_steps, detour = job
    configure_vulkan()
    import gymnasium as gym
    from mani_skill.utils.wrappers import FlattenActionSpaceWrapper, RecordEpisode

    from crl.envs.registered import register_tasks
    from crl.experts import make_expert

    register_tasks()  # ManiSkill's tasks and crl's

    env = gym.make(task.env_id, obs_mode="state_dict", control_mode=task.control_mode, robot_uids=task.robot_uids,
                   max_episode_steps=task.max_episode_steps, sim_backend="physx_cpu", render_backend="cpu", num_envs=1)
    if isinstance(env.unwrapped.single_action_space, gym.spaces.Dict):
        # two-arm tasks: one flat action in the Dict space's order (crl's action_layout); RecordEpisode
        # cannot record a Dict action space
        env = FlattenActionSpaceWrapper(env)
    detoured = execution_detour(env, detour) if detour > 0 else None
    noisy = execution_noise(detoured or env, noise, task.num_agents, noise_steps) if noise > 0 else None
    env = RecordEpisode(noisy or detoured or env, out_dir, trajectory_name=name, save_video=False, save_on_reset=False, record_reward=False,
                        source_type="crl_expert", source_desc=f"crl.experts scripted expert for {task.env_id}"
                        + (f", executed with N(0, {noise}^2) noise on the arms for {noise_steps} steps (DART), recorded clean" if noise > 0 else "")
                        + (f", the first 0..{detour} steps executed toward another cube, the expert's action recorded" if detour > 0 else ""))
    expert, kept = make_expert(task.env_id), []
    for seed in seeds:
        for wrapper in (noisy, detoured):
            if wrapper is not None:
                wrapper.generator.manual_seed(seed)
        env.reset(seed=seed)
        for _ in range(task.max_episode_steps):
            _, _, _, _, info = env.step(expert(env))
            if bool(info["success"].reshape(-1)[0]):
                kept.append(seed)
                break
        env.flush_trajectory(save=bool(kept) and kept[-1] == seed)
    env.close()
    return Path(out_dir) / f"{name}.h5", kept
