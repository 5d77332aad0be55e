"""Scripted experts for ManiSkill's two-Panda tasks, acting from the simulator's ground truth.

TwoRobotPickCube: two Pandas face each other across the table (bases at y = -0.75 and +0.75, turned to
face each other), the cube spawns within the left arm's reach only, the goal (up to 32 cm above
the table) within the right arm's only. Coordination comes from the expert, through the table:

1. the left arm grasps the cube and places it at the hand-over point between the arms;
2. it lets go and withdraws to its start;
3. the right arm, once the left is clear, grasps the cube there and carries it to the goal, where
   it holds still (success needs the right arm static with the cube at the goal).

TwoRobotStackCube (see :class:`TwoRobotStackCubeExpert`): the left arm lifts the blue cube out of
the way and waits, the right arm places the green cube on the target and withdraws, then the left
stacks the blue cube on it and lets go.

Like the single-arm experts they are stateless (each phase is read from the poses), so it can take
over from any state. Each arm's action is ``[dx, dy, dz, gripper]`` in its own base frame
(``pd_ee_delta_pos`` translates in the robot's root frame), flattened in agent order.
"""

from __future__ import annotations

import torch

from crl.experts.panda import ACTION_SCALE_M, CLOSED, OPEN

__all__ = ["TwoRobotPickCubeExpert", "TwoRobotStackCubeExpert"]


def _rotation(quaternion: torch.Tensor) -> torch.Tensor:
    """The 3x3 rotation matrix of a unit quaternion ``(w, x, y, z)`` (SAPIEN's order)."""
    w, x, y, z = quaternion.tolist()
    return torch.tensor([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


class _Arm:
    """One Panda of a two-robot scene: where its TCP is and how to move it, in world coordinates."""

    def __init__(self, agent, gain: float):
        self.agent, self.gain = agent, gain
        self.to_base = _rotation(agent.robot.pose.q[0].float()).T  # world -> base-frame directions

    @property
    def tcp(self) -> torch.Tensor:
        return self.agent.tcp.pose.p[0].float()

    @property
    def width(self) -> float:
        return float(self.agent.robot.get_qpos()[0, -2:].sum())

    def holding(self, cube: torch.Tensor, size: float = 0.04) -> bool:
        return bool(torch.linalg.norm(cube - self.tcp) < size / 2) and 0.01 < self.width < 1.5 * size

    def move(self, target: torch.Tensor, gripper: float) -> torch.Tensor:
        delta = self.to_base @ (self.gain * (target - self.tcp) / ACTION_SCALE_M)
        return torch.cat([torch.clamp(delta, -1.0, 1.0), torch.tensor([gripper])])

    def stay(self, gripper: float = OPEN) -> torch.Tensor:
        return torch.tensor([0.0, 0.0, 0.0, gripper])


class _TwoArmExpert:
    """What both two-arm experts share: the gain and tolerance checks and reading the env's base."""

    env_ids: tuple[str, ...] = ()
    #: each arm's control mode
    control_mode = "pd_ee_delta_pos"

    def __init__(self, gain: float = 1.0, tolerance: float = 0.01):
        if not 0 < gain <= 2:
            raise ValueError(f"gain={gain} must be in (0, 2]: the fraction of the offset to the waypoint moved per step")
        self.gain, self.tolerance = gain, tolerance

    def __call__(self, env) -> torch.Tensor:
        base = env.unwrapped
        if base.spec is not None and base.spec.id not in self.env_ids:
            raise ValueError(f"{type(self).__name__} solves {list(self.env_ids)}, not {base.spec.id}")
        return self.act(base)

    def act(self, base) -> torch.Tensor:  # pragma: no cover - every expert defines it
        raise NotImplementedError


class TwoRobotPickCubeExpert(_TwoArmExpert):
    """TwoRobotPickCube: a hand-over through the table (see the module docstring).

    Args:
        gain: fraction of the remaining offset to a waypoint moved per step (as the Panda experts);
            1.0 takes ~40 steps (0.5: ~72) of the 100-step limit, 10 of 10 held-out seeds either way.
        tolerance: metres within which a waypoint counts as reached.
        handover_y: the hand-over point's y (the arms' bases are at -0.75 and +0.75).

    Example:
        >>> expert = TwoRobotPickCubeExpert()
        >>> action = expert(env._env)  # (8,): [left dx dy dz grip | right dx dy dz grip]
    """

    env_ids = ("TwoRobotPickCube-v1", "TwoRobotPickCubeGoal-v1")
    HOVER = 0.06  # travel height above a cube before descending onto it
    TABLE_Z = 0.02  # a resting cube's centre (its half-size)

    def __init__(self, gain: float = 1.0, tolerance: float = 0.01, handover_y: float = 0.0):
        super().__init__(gain, tolerance)
        self.handover_y = handover_y

    def act(self, base) -> torch.Tensor:
        left, right = _Arm(base.left_agent, self.gain), _Arm(base.right_agent, self.gain)
        cube, goal = base.cube.pose.p[0].float(), base.goal_site.pose.p[0].float()
        handover = torch.tensor([float(cube[0]), self.handover_y, self.TABLE_Z])
        home_left = torch.tensor([0.0, -0.15, 0.16])  # about where the left TCP starts

        if right.holding(cube):  # 3: carry the cube (not the TCP) to the goal and hold still there
            return torch.cat([left.move(home_left, OPEN), right.move(right.tcp + (goal - cube), CLOSED)])
        if left.holding(cube):  # 1: carry it to the hand-over point, lower it, let go
            if float(cube[1]) < self.handover_y - 0.01:
                above = torch.cat([handover[:2], torch.tensor([max(float(cube[2]), self.TABLE_Z + self.HOVER)])])
                target = above if torch.linalg.norm(cube[:2] - handover[:2]) > 2 * self.tolerance else handover
            else:
                target = handover
            if torch.linalg.norm(cube - handover) < self.tolerance:
                return torch.cat([left.stay(OPEN), right.stay(OPEN)])
            return torch.cat([left.move(left.tcp + (target - cube), CLOSED), right.stay(OPEN)])
        if float(cube[1]) < self.handover_y - 0.02:  # on the left's side: the left arm picks it
            return torch.cat([self._reach_and_grasp(left, cube), right.stay(OPEN)])
        # 2: on the hand-over point (or the right's side): the left withdraws, the right picks it up once clear
        away = torch.cat([left.tcp[:2], torch.tensor([max(float(left.tcp[2]), float(cube[2]) + 0.1)])])
        left_clear = torch.linalg.norm(left.tcp[:2] - cube[:2]) > 0.08 or float(left.tcp[2]) > float(cube[2]) + 0.08
        left_action = left.move(away if not left_clear else home_left, OPEN)
        right_action = self._reach_and_grasp(right, cube) if left_clear else right.stay(OPEN)
        return torch.cat([left_action, right_action])

    def _reach_and_grasp(self, arm: _Arm, cube: torch.Tensor) -> torch.Tensor:
        return _reach_and_grasp(arm, cube, self.HOVER, self.tolerance)


def _reach_and_grasp(arm: _Arm, cube: torch.Tensor, hover: float, tolerance: float) -> torch.Tensor:
    """Go above the cube, descend onto its centre, close; reopen after a missed grasp."""
    above = cube + torch.tensor([0.0, 0.0, hover])
    if arm.width < 0.01:  # closed on nothing: lift and reopen
        return arm.move(torch.maximum(arm.tcp, above), OPEN)
    if torch.linalg.norm(arm.tcp[:2] - cube[:2]) > 2 * tolerance:
        return arm.move(above, OPEN)
    if torch.linalg.norm(arm.tcp - cube) < tolerance:
        return arm.move(cube, CLOSED)
    return arm.move(cube, OPEN)


def _carry(arm: _Arm, cube: torch.Tensor, target: torch.Tensor, clearance: float, tolerance: float) -> torch.Tensor:
    """Move a held cube to ``target``: at ``clearance`` above it until over it, then straight down."""
    if torch.linalg.norm(cube[:2] - target[:2]) > tolerance:
        height = max(float(cube[2]), float(target[2]) + clearance)
        waypoint = torch.cat([target[:2], torch.tensor([height])])
        if torch.linalg.norm(cube[:2] - target[:2]) > 3 * tolerance and float(cube[2]) < float(target[2]) + clearance - tolerance:
            waypoint = torch.cat([cube[:2], torch.tensor([height])])  # up first, then across
        return arm.move(arm.tcp + (waypoint - cube), CLOSED)
    return arm.move(arm.tcp + (target - cube), CLOSED)


class TwoRobotStackCubeExpert(_TwoArmExpert):
    """TwoRobotStackCube: the green cube B onto the target, the blue cube A onto B, both released.

    The target lies on the left arm's side (y = -0.1), beyond the right arm's reach at table height
    (it gets to y ~ -0.03 with the gripper down), and B spawns beyond the left's. So the right arm
    brings B to the hand-over line (y = 0) and withdraws; the left arm moves A off the target if it
    lies there, places B on the target, then stacks A on B and lets go (success needs neither cube
    grasped). At ``gain=1.0``: 74-82 steps of the 100-step limit; 30 of 30 held-out seeds from reset.
    """

    env_ids = ("TwoRobotStackCube-v1",)
    HOVER = 0.06
    TABLE_Z = 0.02
    STACK_HEIGHT = 0.04  # A's centre above B's when stacked
    HANDOVER_Y = 0.0
    PARK_Y = -0.22  # where A waits when it lay on the target: 12 cm from the target's centre line

    def act(self, base) -> torch.Tensor:
        left, right = _Arm(base.left_agent, self.gain), _Arm(base.right_agent, self.gain)
        a, b = base.cubeA.pose.p[0].float(), base.cubeB.pose.p[0].float()
        goal = base.goal_region.pose.p[0].float()
        tol = self.tolerance
        on_table = lambda cube: abs(float(cube[2]) - self.TABLE_Z) < 0.005  # noqa: E731
        b_at_goal = bool(torch.linalg.norm(b[:2] - goal[:2]) < 0.05) and on_table(b) and not left.holding(b)
        on_b = b + torch.tensor([0.0, 0.0, self.STACK_HEIGHT])
        a_stacked = bool(torch.linalg.norm(a[:2] - b[:2]) < 0.01) and abs(float(a[2] - on_b[2])) < 0.005
        a_blocks_goal = bool(torch.linalg.norm(a[:2] - goal[:2]) < 0.08) and not a_stacked
        b_on_right_side = float(b[1]) > self.HANDOVER_Y + 0.03

        # the right arm: B to the hand-over line, let go, withdraw
        handover = torch.tensor([float(b[0]), self.HANDOVER_Y, self.TABLE_Z])
        if right.holding(b) and torch.linalg.norm(b - handover) > tol:
            right_action = _carry(right, b, handover, 0.05, tol)
        elif right.holding(b) or not b_on_right_side:
            home = torch.tensor([float(right.tcp[0]), 0.15, 0.18])
            up = right.tcp + torch.tensor([0.0, 0.0, 0.1])
            right_action = right.move(home if float(right.tcp[2]) > float(b[2]) + 0.06 else up, OPEN)
        else:
            right_action = _reach_and_grasp(right, b, self.HOVER, tol)
        right_clear = float(right.tcp[1]) > float(b[1]) + 0.1 or float(right.tcp[2]) > float(b[2]) + 0.1

        # the left arm
        if a_stacked:  # let go and back off upwards
            left_action = left.move(torch.cat([left.tcp[:2], a[2:] + 0.08]), OPEN) if not left.holding(a) or left.width > 0.045 \
                else left.move(left.tcp, OPEN)
        elif left.holding(b):
            target = torch.tensor([float(goal[0]), float(goal[1]), self.TABLE_Z])
            near = torch.linalg.norm(b - target) < tol
            left_action = left.move(left.tcp, OPEN) if near else _carry(left, b, target, 0.05, tol)
        elif left.holding(a):
            if b_at_goal:
                left_action = _carry(left, a, on_b + torch.tensor([0.0, 0.0, 0.002]), 0.03, tol / 2)
            else:  # park it off the target
                park = torch.tensor([float(a[0]), self.PARK_Y, self.TABLE_Z])
                near = torch.linalg.norm(a - park) < tol
                left_action = left.move(left.tcp, OPEN) if near else _carry(left, a, park, 0.05, tol)
        elif b_at_goal:
            left_action = _reach_and_grasp(left, a, self.HOVER, tol)
        elif a_blocks_goal:
            left_action = _reach_and_grasp(left, a, self.HOVER, tol)
        elif not b_on_right_side and not right.holding(b) and right_clear:
            left_action = _reach_and_grasp(left, b, self.HOVER, tol)
        else:  # wait clear of the hand-over line
            left_action = left.move(torch.tensor([float(left.tcp[0]), -0.2, 0.15]), OPEN)
        return torch.cat([left_action, right_action])
