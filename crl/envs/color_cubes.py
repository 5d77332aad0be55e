"""Scenes where only the instruction says what to do: several coloured cubes, one task named by colour.

Each episode shows every cube of :data:`PALETTE` (four 4 cm cubes of different colours); where each
lies is drawn from the episode's seed alone, not from the task, so one seed is one scene under every
instruction of the suite (LIBERO-Goal's design: the same layout, only the goal differs). Demos of the
suite's tasks share their seeds, so the training data holds each scene under six instructions and the
frame alone cannot say what to do. The suite's ``-v1`` scenes showed three of the four colours, drawn
per task (the named ones always among them): no scene appeared under two instructions, and a policy
fitted its demos from the layout alone (training loss 0.04, 3% held-out, the instruction ignored).
Two families, one ManiSkill task id per named colour (so every crl data path, which knows tasks by
id, serves them unchanged):

- ``Pick<Colour>Cube-v2`` (:class:`PickColorCubeEnv`): ManiSkill's PickCube with distractors.
  Success is ManiSkill's, judged on the named cube only: it within 2.5 cm of the goal and the robot
  static. Placing another cube there is not a success. ``is_other_grasped`` reports a grasped
  distractor, the mistake a policy that ignores the instruction makes.
- ``Stack<Top>On<Base>-v2`` (:class:`StackColorCubeEnv`): ManiSkill's StackCube with two distractors:
  the named top cube on the named base cube, released and static.

Both observe ``goal_pos`` (the pick goal; zeros for stacking, whose goal is the base cube, named
only by the instruction) so one policy's proprio has one layout across the suite.

Imported by :func:`crl.envs.registered.register_tasks` after the Vulkan set-up (it imports ManiSkill).
"""

from __future__ import annotations

import sapien
import torch
from mani_skill.envs.tasks.tabletop.pick_cube import PickCubeEnv
from mani_skill.envs.tasks.tabletop.stack_cube import StackCubeEnv
from mani_skill.envs.utils import randomization
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose

from crl.envs.tasks import COLOR_RGBA, COLOR_TASK_VERSION, STACK_PAIRS, color_tasks

__all__ = ["PALETTE", "PickColorCubeEnv", "StackColorCubeEnv", "register_color_tasks", "COLOR_TASK_IDS"]

#: colour name -> RGBA (crl.envs.tasks.COLOR_RGBA, kept there so that code without ManiSkill reads it too)
PALETTE = COLOR_RGBA
HALF_SIZE = 0.02
#: cube centres are drawn in [-SPAWN, SPAWN]^2 (PickCube's spawn area is +-5 cm; four cubes need room)
SPAWN = 0.1
#: least distance between two cube centres: a 4 cm cube turned 45 degrees spans 5.7 cm, plus room for a finger
MIN_GAP = 0.07


def _place(n: int, attempts: int = 300) -> torch.Tensor:
    """``n`` cube centres (n, 2) in the spawn square, pairwise at least :data:`MIN_GAP` apart
    (rejection sampling with the episode's torch RNG, as ManiSkill's own samplers use; four cubes
    are accepted on 12% of draws, so 300 attempts fail with probability ~1e-16)."""
    for _ in range(attempts):
        xy = (torch.rand((n, 2)) * 2 - 1) * SPAWN
        if n < 2 or torch.pdist(xy).min() >= MIN_GAP:
            return xy
    raise RuntimeError(f"could not place {n} cubes {MIN_GAP} m apart in +-{SPAWN} m after {attempts} draws")


class _ColorScene:
    """The shared scene: one cube per palette colour, all on the table, placed from the seed alone."""

    #: the colours the task names: what success reads, never where the cubes lie
    named: tuple[str, ...] = ()

    def _build_cubes(self) -> None:
        self.cubes = {
            name: actors.build_cube(self.scene, half_size=HALF_SIZE, color=rgba, name=f"{name}_cube",
                                    initial_pose=sapien.Pose(p=[0.1 * i, 0.0, HALF_SIZE]))
            for i, (name, rgba) in enumerate(PALETTE.items())
        }

    def _place_cubes(self, b: int) -> None:
        """Every cube's pose, in palette order, from the episode's RNG only (CPU simulation: one env, ``b == 1``)."""
        if b != 1:
            raise ValueError(f"{type(self).__name__} places cubes for one env at a time (the CPU simulator), got {b}")
        xy = _place(len(PALETTE))
        for i, name in enumerate(PALETTE):
            xyz = torch.cat([xy[i], torch.tensor([HALF_SIZE])])[None]
            q = randomization.random_quaternions(1, lock_x=True, lock_y=True)
            self.cubes[name].set_pose(Pose.create_from_pq(xyz, q))

    def _others(self) -> list:
        return [cube for name, cube in self.cubes.items() if name not in self.named]


class PickColorCubeEnv(_ColorScene, PickCubeEnv):
    """PickCube with three coloured cubes: the one :attr:`target` names to the goal."""

    target = "red"

    def __init__(self, *args, **kwargs):
        self.named = (self.target,)
        super().__init__(*args, **kwargs)

    def _load_scene(self, options: dict):
        # PickCube's scene with the palette's cubes in place of its one red cube
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self._build_cubes()
        self.cube = self.cubes[self.target]  # what PickCube's success, reward and the expert read
        self.goal_site = actors.build_sphere(self.scene, radius=self.goal_thresh, color=[0, 1, 0, 1], name="goal_site",
                                             body_type="kinematic", add_collision=False, initial_pose=sapien.Pose())
        self._hidden_objects.append(self.goal_site)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            b = len(env_idx)
            self.table_scene.initialize(env_idx)
            self._place_cubes(b)
            goal = torch.zeros((b, 3))
            goal[:, :2] = (torch.rand((b, 2)) * 2 - 1) * SPAWN
            goal[:, 2] = torch.rand(b) * self.max_goal_height + HALF_SIZE
            self.goal_site.set_pose(Pose.create_from_pq(goal))

    def evaluate(self):
        info = super().evaluate()
        info["is_other_grasped"] = torch.stack([self.agent.is_grasping(c) for c in self._others()]).any(0)
        return info


class StackColorCubeEnv(_ColorScene, StackCubeEnv):
    """StackCube with three coloured cubes: :attr:`top` onto :attr:`base`."""

    top, base = STACK_PAIRS[0]  # each registered subclass sets its own

    def __init__(self, *args, **kwargs):
        self.named = (self.top, self.base)
        super().__init__(*args, **kwargs)

    def _load_scene(self, options: dict):
        self.cube_half_size = torch.tensor([HALF_SIZE] * 3, device=self.device)
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self._build_cubes()
        self.cubeA, self.cubeB = self.cubes[self.top], self.cubes[self.base]  # what StackCube's success and the expert read

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            self.table_scene.initialize(env_idx)
            self._place_cubes(len(env_idx))

    def _get_obs_extra(self, info: dict):
        # the suite's common proprio layout; stacking has no goal site (the base cube is the goal)
        return {**super()._get_obs_extra(info), "goal_pos": torch.zeros((self.num_envs, 3), device=self.device)}

    def evaluate(self):
        info = super().evaluate()
        info["is_other_grasped"] = torch.stack([self.agent.is_grasping(c) for c in self._others()]).any(0)
        return info


def _task_classes() -> dict[str, type]:
    """ManiSkill id -> env class, one per crl colour task (:func:`crl.envs.tasks.color_tasks`)."""
    classes = {}
    for name, named in color_tasks().items():
        if name.startswith("Pick"):
            classes[f"{name}-{COLOR_TASK_VERSION}"] = type(f"{name}Env", (PickColorCubeEnv,), {"target": named[0]})
        else:
            classes[f"{name}-{COLOR_TASK_VERSION}"] = type(f"{name}Env", (StackColorCubeEnv,), {"top": named[0], "base": named[1]})
    return classes


_CLASSES = _task_classes()
#: the gym ids :func:`register_color_tasks` registers
COLOR_TASK_IDS = tuple(_CLASSES)


def register_color_tasks() -> None:
    """Register every ``Pick<Colour>Cube-v2`` and ``Stack<Top>On<Base>-v2`` with ManiSkill (100-step limit)."""
    for env_id, cls in _CLASSES.items():
        register_env(env_id, max_episode_steps=100)(cls)
