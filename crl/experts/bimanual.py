"""A scripted expert for ManiSkill's two-Panda TwoRobotPickCube, acting from the simulator's ground truth.

The scene: two Pandas face each other across the table (bases at y = -0.75 and +0.75, turned to
face each other), the cube spawns within the left arm's reach only, the goal (up to 32 cm above
the table) within the right arm's only. Coordination comes from the expert, through the table:

1. the left arm grasps the cube and places it at the hand-over point between the arms;
2. it lets go and withdraws to its start;
3. the right arm, once the left is clear, grasps the cube there and carries it to the goal, where
   it holds still (success needs the right arm static with the cube at the goal).

Like the single-arm experts it is stateless (each phase is read from the poses), so it can take
over from any state. Each arm's action is ``[dx, dy, dz, gripper]`` in its own base frame
(``pd_ee_delta_pos`` translates in the robot's root frame), flattened in agent order.
"""

from __future__ import annotations

import torch

from crl.experts.panda import ACTION_SCALE_M, CLOSED, OPEN

__all__ = ["TwoRobotPickCubeExpert"]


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


class TwoRobotPickCubeExpert:
    """TwoRobotPickCube: a hand-over through the table (see the module docstring).

    Args:
        gain: fraction of the remaining offset to a waypoint moved per step (as the Panda experts).
        tolerance: metres within which a waypoint counts as reached.
        handover_y: the hand-over point's y (the arms' bases are at -0.75 and +0.75).

    Example:
        >>> expert = TwoRobotPickCubeExpert()
        >>> action = expert(env._env)  # (8,): [left dx dy dz grip | right dx dy dz grip]
    """

    env_ids = ("TwoRobotPickCube-v1",)
    HOVER = 0.06  # travel height above a cube before descending onto it
    TABLE_Z = 0.02  # a resting cube's centre (its half-size)

    def __init__(self, gain: float = 0.5, tolerance: float = 0.01, handover_y: float = 0.0):
        if not 0 < gain <= 2:
            raise ValueError(f"gain={gain} must be in (0, 2]: the fraction of the offset to the waypoint moved per step")
        self.gain, self.tolerance, self.handover_y = gain, tolerance, handover_y

    def __call__(self, env) -> torch.Tensor:
        base = env.unwrapped
        if base.spec is not None and base.spec.id not in self.env_ids:
            raise ValueError(f"{type(self).__name__} solves {list(self.env_ids)}, not {base.spec.id}")
        return self.act(base)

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
        """Go above the cube, descend onto its centre, close; reopen after a missed grasp."""
        above = cube + torch.tensor([0.0, 0.0, self.HOVER])
        if arm.width < 0.01:  # closed on nothing: lift and reopen
            return arm.move(torch.maximum(arm.tcp, above), OPEN)
        if torch.linalg.norm(arm.tcp[:2] - cube[:2]) > 2 * self.tolerance:
            return arm.move(above, OPEN)
        if torch.linalg.norm(arm.tcp - cube) < self.tolerance:
            return arm.move(cube, CLOSED)
        return arm.move(cube, OPEN)
