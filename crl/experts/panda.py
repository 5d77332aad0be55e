"""Scripted experts for the single-Panda tasks, acting from the simulator's ground truth.

Each expert is a function of the current simulator state only (object poses, goal, TCP position,
gripper width, ManiSkill's own grasp test): it keeps no memory between calls, so it can be asked
"what now?" from any state a policy reaches, which is what labelling states for DAgger needs and
what ManiSkill's motion planner (whole episodes from reset) cannot answer.

Actions are in ``pd_ee_delta_pos``: ``[dx, dy, dz, gripper]`` in ``[-1, 1]``, where 1 on an arm
axis asks for a 10 cm end-effector displacement (ManiSkill's Panda controller bounds) in the robot
base frame (which the tabletop tasks align with the world axes) and the gripper is 1 open, -1 closed.
Each step moves the TCP toward a waypoint by ``gain`` times the remaining offset, so motions slow
down as they arrive, as a proportional controller does.
"""

from __future__ import annotations

import torch
from mani_skill.utils.geometry.rotation_conversions import quaternion_to_matrix

from crl.envs.tasks import COLOR_TASK_VERSION, color_tasks

__all__ = ["EXPERT_CONTROL_MODE", "PandaExpert", "PickCubeExpert", "StackCubeExpert", "PushCubeExpert"]

#: the control mode every Panda expert acts in
EXPERT_CONTROL_MODE = "pd_ee_delta_pos"
OPEN, CLOSED = 1.0, -1.0
#: ManiSkill's ``pd_ee_delta_pos`` maps an action of 1 to this many metres (``pos_upper``).
ACTION_SCALE_M = 0.1


class PandaExpert:
    """Base of the Panda experts: reading the scene and turning a waypoint into an action.

    Args:
        gain: fraction of the remaining offset to the waypoint asked for in one step. 0.5 gives
            PickCube episodes of ~32 steps (motion-planned demos take ~78), 0.3 ~55, 1.0 ~19; all
            three succeed on 50 of 50 held-out seeds (``benchmarks/expert.py`` measures it).
        tolerance: metres within which a waypoint counts as reached.
    """

    #: the ManiSkill task ids this expert solves
    env_ids: tuple[str, ...] = ()
    #: the control mode its actions are in (the task's ``control_mode`` must be this one)
    control_mode: str = EXPERT_CONTROL_MODE

    def __init__(self, gain: float = 0.5, tolerance: float = 0.01):
        if not 0 < gain <= 2:
            raise ValueError(f"gain={gain} must be in (0, 2]: the fraction of the offset to the waypoint moved per step")
        if tolerance <= 0:
            raise ValueError(f"tolerance={tolerance} must be positive (metres)")
        self.gain, self.tolerance = gain, tolerance

    def __call__(self, env) -> torch.Tensor:
        """The next action ``(4,)`` for the ManiSkill env ``env`` (its ``unwrapped`` base is read)."""
        base = env.unwrapped
        if base.spec is not None and self.env_ids and base.spec.id not in self.env_ids:
            raise ValueError(f"{type(self).__name__} solves {list(self.env_ids)}, not {base.spec.id}")
        return self.act(base)

    def act(self, base) -> torch.Tensor:  # pragma: no cover - every expert defines it
        raise NotImplementedError

    # -- reading the scene (batch of one: the CPU simulator hosts one env) ------------------------

    @staticmethod
    def tcp(base) -> torch.Tensor:
        return base.agent.tcp.pose.p[0].float()

    @staticmethod
    def gripper_width(base) -> float:
        """Distance between the two fingers in metres (0 closed, 0.08 fully open)."""
        return float(base.agent.robot.get_qpos()[0, -2:].sum())

    def holding(self, base, obj, size: float = 0.04) -> bool:
        """Whether the fingers hold ``obj`` (a cube ``size`` wide), judged from poses and finger
        positions alone: its centre between the fingers (in the TCP's frame: within half the
        gripper's opening along the closing axis, within the cube's half-size plus a finger pad's
        ~1 cm along the other two) and the fingers closed onto it, not on nothing.

        ManiSkill's ``is_grasping`` reads contact forces, which a physics step computes and
        ``set_state_dict`` does not restore, so an expert asked about a copied state would see the
        copy's stale contacts; geometry is part of the state. A ball of ``size / 2`` around the TCP
        (the test before) called 61 of 284 grasped steps of the StackCube BC policy (12 episodes,
        ``is_grasping`` true) "not holding": it pinches the cube 2.3 cm off its centre along the
        fingers' width, and a label there said "let go and grasp again".
        """
        width = self.gripper_width(base)
        tcp = base.agent.tcp.pose
        local = quaternion_to_matrix(tcp.q[0].float()).T @ (obj.pose.p[0].float() - tcp.p[0].float())  # x, y (closing), z (approach)
        between = abs(float(local[1])) < width / 2 and abs(float(local[0])) < size / 2 + 0.01 and abs(float(local[2])) < size / 2 + 0.01
        # a cube turned about z is held across its width (0.04) up to its diagonal (0.057); fully
        # open is 0.08, closed on nothing under 0.01
        return between and 0.01 < width < 1.5 * size

    # -- acting ------------------------------------------------------------------------------------

    def move(self, tcp: torch.Tensor, target: torch.Tensor, gripper: float) -> torch.Tensor:
        """The action that moves the TCP ``gain`` of the way to ``target`` with the gripper as given."""
        delta = torch.clamp(self.gain * (target - tcp) / ACTION_SCALE_M, -1.0, 1.0)
        return torch.cat([delta, torch.tensor([gripper])])

    def hover_over(self, base, obj, hover: float = 0.06) -> torch.Tensor:
        """Toward ``hover`` metres above ``obj`` with the gripper open: the approach of a grasp,
        without the grasp (a detour toward an object the task does not name, ``data.expert_detour``)."""
        return self.move(self.tcp(base), obj.pose.p[0].float() + torch.tensor([0.0, 0.0, hover]), OPEN)

    def reach_and_grasp(self, base, obj, tcp: torch.Tensor, hover: float = 0.06) -> torch.Tensor:
        """Go above ``obj``, descend onto its centre, close; reopen after a missed grasp."""
        centre = obj.pose.p[0].float()
        width = self.gripper_width(base)
        above = centre + torch.tensor([0.0, 0.0, hover])
        if width < 0.01:  # closed on nothing: lift and reopen
            return self.move(tcp, torch.maximum(tcp, above), OPEN)
        if torch.linalg.norm(tcp[:2] - centre[:2]) > 2 * self.tolerance:
            # not above it yet: travel at hover height (never sweep through the object)
            return self.move(tcp, above, OPEN)
        if torch.linalg.norm(tcp - centre) < self.tolerance:
            return self.move(tcp, centre, CLOSED)
        return self.move(tcp, centre, OPEN)


class PickCubeExpert(PandaExpert):
    """PickCube: grasp the cube, carry it to the goal and hold still there.

    Example:
        >>> expert = PickCubeExpert()
        >>> action = expert(env._env)  # env: a crl ManiSkillEnv("PickCube")
    """

    #: the colour suite's pick tasks point ``base.cube`` at the named cube (crl/envs/color_cubes.py)
    env_ids = ("PickCube-v1", *(f"{n}-{COLOR_TASK_VERSION}" for n in color_tasks() if n.startswith("Pick")))

    def act(self, base) -> torch.Tensor:
        tcp = self.tcp(base)
        if self.holding(base, base.cube):
            cube, goal = base.cube.pose.p[0].float(), base.goal_site.pose.p[0].float()
            return self.move(tcp, tcp + (goal - cube), CLOSED)  # the cube, not the TCP, to the goal
        return self.reach_and_grasp(base, base.cube, tcp)


class StackCubeExpert(PandaExpert):
    """StackCube: grasp the red cube A, carry it above the green cube B, lower it on, release, back off.

    Success needs A on B, A static and A released, so after the release the gripper opens and lifts away.
    """

    #: the colour suite's stacking tasks point ``cubeA`` / ``cubeB`` at the named top / base cube
    env_ids = ("StackCube-v1", *(f"{n}-{COLOR_TASK_VERSION}" for n in color_tasks() if n.startswith("Stack")))
    #: A's centre this far above B's when stacked (two 2 cm half-sizes)
    STACK_HEIGHT = 0.04

    def act(self, base) -> torch.Tensor:
        tcp = self.tcp(base)
        a, b = base.cubeA.pose.p[0].float(), base.cubeB.pose.p[0].float()
        on_top = b + torch.tensor([0.0, 0.0, self.STACK_HEIGHT])
        placed = torch.linalg.norm(a[:2] - b[:2]) < 0.01 and abs(float(a[2] - on_top[2])) < 0.005
        if self.holding(base, base.cubeA):
            if placed:
                return self.move(tcp, tcp, OPEN)  # release where it is
            xy_error = torch.linalg.norm(a[:2] - b[:2])
            if xy_error > 0.005:  # carry A above B first, clear of B's top
                carry = on_top + torch.tensor([0.0, 0.0, 0.03])
                target = torch.cat([on_top[:2], torch.maximum(a[2:], carry[2:])]) if xy_error > 0.02 else carry
                return self.move(tcp, tcp + (target - a), CLOSED)
            return self.move(tcp, tcp + (on_top + torch.tensor([0.0, 0.0, 0.002]) - a), CLOSED)
        if placed:  # released: open fully and back off upwards so A stays still
            return self.move(tcp, torch.cat([tcp[:2], a[2:] + 0.08]), OPEN)
        return self.reach_and_grasp(base, base.cubeA, tcp)


class PushCubeExpert(PandaExpert):
    """PushCube: put the closed gripper behind the cube on the line to the goal, then push along it."""

    env_ids = ("PushCube-v1",)
    #: the TCP's height while pushing (the cube's centre is at its 2 cm half-size)
    PUSH_HEIGHT = 0.02
    #: how far behind the cube's centre the TCP starts a push: half the cube plus the finger's reach
    BEHIND = 0.04

    def act(self, base) -> torch.Tensor:
        tcp = self.tcp(base)
        cube, goal = base.obj.pose.p[0].float(), base.goal_region.pose.p[0].float()
        to_goal = goal[:2] - cube[:2]
        direction = to_goal / torch.linalg.norm(to_goal).clamp_min(1e-6)
        start = torch.cat([cube[:2] - self.BEHIND * direction, torch.tensor([self.PUSH_HEIGHT])])
        along = float(torch.dot(tcp[:2] - cube[:2], direction))  # negative: behind the cube
        across = float(torch.abs(direction[0] * (tcp[1] - cube[1]) - direction[1] * (tcp[0] - cube[0])))
        if along < -0.02 and across < self.tolerance and tcp[2] < self.PUSH_HEIGHT + self.tolerance:
            # in place behind the cube: push its centre onto the goal's
            target = torch.cat([tcp[:2] + to_goal, torch.tensor([self.PUSH_HEIGHT])])
            return self.move(tcp, target, CLOSED)
        if torch.linalg.norm(tcp[:2] - start[:2]) > self.tolerance:
            # travel to the start above the cube's height, so the way there never knocks it
            hover = torch.cat([start[:2], torch.tensor([self.PUSH_HEIGHT + 0.05])])
            if along > -0.02 and tcp[2] < self.PUSH_HEIGHT + 0.03:  # beside or in front of the cube: up first
                return self.move(tcp, torch.cat([tcp[:2], hover[2:]]), CLOSED)
            return self.move(tcp, hover, CLOSED)
        return self.move(tcp, start, CLOSED)
