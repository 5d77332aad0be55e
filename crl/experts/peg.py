"""A scripted expert for PegInsertionSide, acting from the simulator's ground truth in ``pd_ee_delta_pose``.

The peg lies on the table turned about z; the box's hole faces it sideways with 3 mm of clearance
around a square peg 3-5 cm wide, so the peg must be turned to the hole's axis (position-only
control cannot) and brought onto that axis to within ~2.5 mm before it goes in.

1. Not holding the peg: turn the gripper to point down with the fingers across the peg, go above
   the peg's white half (its tail, so the orange head stays free of the box), descend, close.
2. Holding it, off the hole's axis: bring the peg, as it sits in the hand now, to the pre-insert
   pose (on the hole's axis, turned to it, its head 2 cm short of the box's face).
3. On the axis: push it along the axis, slower the further off the axis it is, until the head is
   1 cm past the hole's centre (success: the head within 1.5 cm of the centre, inside the hole); a
   little off the axis, hold still along it and re-centre; far off (or jammed), back to step 2.

Targets are peg poses; the TCP's target is the peg's target composed with where the peg sits in
the hand (read every step), so a peg that slips or turns in the grasp is still put on the axis.
While the peg is held, the arm controller's last shortfall (its target less the TCP's pose: the
peg's weight holds the hand ~3 mm short) is added to the action (:meth:`PegInsertionSideExpert.sag`);
without it the hand settles off the axis by more than the clearance and 2 of 10 seeds failed.

Like the other experts it keeps no memory, but it reads that one piece of controller state
besides the scene's poses, which ``get_state_dict`` does not carry; and the task rebuilds the peg
and box with new sizes at every reset, which a state dict does not carry either. Both travel in
:func:`~crl.experts.labeller.scene_state` (the episode's seed, from which the copy builds the same peg
and box, and the controllers' targets), so :class:`~crl.experts.ExpertLabeller` labels this task too.

Actions are ``[dx, dy, dz, rx, ry, rz, gripper]`` in ``[-1, 1]``: a translation (1 = 10 cm) in the
robot's base frame and a rotation (1 = 0.1 rad) about axes aligned with it.
"""

from __future__ import annotations

import torch
from mani_skill.utils.geometry.rotation_conversions import matrix_to_axis_angle, quaternion_to_matrix
from mani_skill.utils.structs import Pose

from crl.experts.panda import ACTION_SCALE_M, CLOSED, OPEN, PandaExpert

__all__ = ["PegInsertionSideExpert"]

#: ManiSkill's ``pd_ee_delta_pose`` maps a rotation action of 1 to this many radians (``rot_upper``).
ROTATION_SCALE_RAD = 0.1


class PegInsertionSideExpert(PandaExpert):
    """PegInsertionSide: grasp the peg by its tail, turn it onto the hole's axis, push it in.

    Args:
        gain: fraction of the remaining pose error asked for in one step on the way to the grasp.
        tolerance: metres within which a waypoint counts as reached.
        on_axis: metres off the hole's axis (of the head; the tail may be twice as far) below which
            the push goes on; 1.5 times as much once the head is in the hole.
        carry_gain: ``gain`` while the peg is held.

    Example:
        >>> expert = PegInsertionSideExpert()
        >>> action = expert(env._env)  # env: a crl ManiSkillEnv("PegInsertionSide"), 7 action entries
    """

    env_ids = ("PegInsertionSide-v1",)
    control_mode = "pd_ee_delta_pose"
    #: how far short of the box's face the head waits before the push (metres)
    PRE_INSERT = 0.02
    #: how far past the hole's centre the push aims (success needs the head within 1.5 cm of it)
    PAST_CENTRE = 0.01
    #: the push's target at most this far ahead of the head (a step moves ``gain`` of it)
    PUSH_STEP = 0.01

    def __init__(self, gain: float = 0.5, tolerance: float = 0.01, on_axis: float = 0.0025, carry_gain: float = 1.0):
        super().__init__(gain, tolerance)
        if on_axis <= 0:
            raise ValueError(f"on_axis={on_axis} must be positive (metres)")
        if not 0 < carry_gain <= 2:
            raise ValueError(f"carry_gain={carry_gain} must be in (0, 2]: the fraction of the pose error moved per step")
        self.on_axis, self.carry_gain = on_axis, carry_gain

    def act(self, base) -> torch.Tensor:
        tcp, peg = base.agent.tcp.pose, base.peg.pose
        half_length, radius = (float(v) for v in base.peg_half_sizes[0, :2])
        if not self.holding_peg(base, half_length, radius):
            return self.grasp(base, tcp, peg, half_length, radius)
        # the peg's pose in the hole's frame (x: into the hole) and its head's and tail's offsets from the axis
        in_hole = base.box_hole_pose.inv() * peg
        head = (in_hole * Pose.create_from_pq(p=[half_length, 0, 0])).p[0]
        tail = (in_hole * Pose.create_from_pq(p=[-half_length, 0, 0])).p[0]
        # the head within on_axis of the axis and the tail within twice that (the peg tilted by < ~1 degree)
        off_axis = max(float(torch.linalg.norm(head[1:])), float(torch.linalg.norm(tail[1:])) / 2)
        entered = float(head[0]) > -half_length  # the head is past the box's face
        limit = self.on_axis * (1.5 if entered else 1.0)  # once in, the hole itself holds the peg near the axis
        pre_insert = -half_length - self.PRE_INSERT
        if off_axis < limit:  # push along the axis, slower the further off it (no push at the limit)
            depth = min(self.PAST_CENTRE, float(head[0]) + self.PUSH_STEP * (1 - off_axis / limit))
        elif off_axis < 2 * limit:  # a little off: hold still along the axis (or come up to the pre-insert pose) and re-centre
            depth = max(float(head[0]), pre_insert)
        else:  # far off (or jammed in the hole): to the pre-insert pose
            depth = pre_insert
        target_peg = base.box_hole_pose * Pose.create_from_pq(p=[depth - half_length, 0, 0])
        action = self.move_pose(tcp, target_peg * (peg.inv() * tcp), CLOSED, gain=self.carry_gain)
        action[:6] = torch.clamp(action[:6] + self.sag(base), -1.0, 1.0)
        return action

    # -- the grasp ---------------------------------------------------------------------------------

    def holding_peg(self, base, half_length: float, radius: float) -> bool:
        """The TCP inside the peg's square section, within its length, and the fingers closed on it
        (its width is ``2 * radius``). From poses and finger positions, as :meth:`holding` is."""
        local = (base.peg.pose.inv() * base.agent.tcp.pose).p[0]
        inside = abs(float(local[0])) < half_length and float(torch.linalg.norm(local[1:])) < radius
        return inside and 0.005 < self.gripper_width(base) < 2 * radius + 0.003

    def grasp(self, base, tcp: Pose, peg: Pose, half_length: float, radius: float) -> torch.Tensor:
        """Turned to point down with the fingers across the peg: above its tail's grasp point, down, close."""
        rotation = quaternion_to_matrix(peg.q[0].float())
        along, across = rotation[:, 0], rotation[:, 1]  # the peg's axis (head at +x) and its side
        # the tail's half, far enough from the head that the fingers stay clear of the box at the end
        point = peg.p[0].float() - max(0.05, half_length / 2 + 0.01) * along
        current = quaternion_to_matrix(tcp.q[0].float())
        if float(torch.dot(current[:, 1], across)) < 0:  # the gripper is symmetric: the nearer way round
            across = -across
        down = torch.tensor([0.0, 0.0, -1.0])
        frame = torch.stack([torch.linalg.cross(across, down), across, down], dim=1)  # TCP x, y (closing), z (approach)
        width, position = self.gripper_width(base), tcp.p[0].float()
        above = point + torch.tensor([0.0, 0.0, 0.06])
        turned = float(torch.linalg.norm(matrix_to_axis_angle(frame @ current.T))) < 0.1
        if width < 0.005:  # closed on nothing: lift and reopen
            goal, gripper = torch.maximum(position, above), OPEN
        elif torch.linalg.norm(position[:2] - point[:2]) > 2 * self.tolerance or not turned:
            goal, gripper = above, OPEN  # above the grasp point first, turned, never sweeping the peg
        elif torch.linalg.norm(position - point) < self.tolerance:
            goal, gripper = point, CLOSED
        else:
            goal, gripper = point, OPEN
        return self._action(position, current, goal, frame, gripper)

    @staticmethod
    def sag(base) -> torch.Tensor:
        """The arm controller's last target pose less the TCP's pose, as an action ``(6,)``: how far the
        peg's weight holds the hand from where it was sent (0 while it is still moving there).

        ``pd_ee_delta_pose`` sends the hand to the current pose plus the action, and the joints' PD
        drives stop short of it under a held peg's weight (~3 mm and 0.005 rad with a 0.4 kg peg),
        so a proportional step alone settles ``sag / gain`` off the axis, more than the hole's 3 mm
        of clearance allows. Adding the last step's shortfall to the next action cancels it.
        """
        arm = base.agent.controller.controllers["arm"]
        if arm._target_pose is None:
            return torch.zeros(6)
        target, current = arm._target_pose, arm.ee_pose_at_base
        shift = (target.p - current.p)[0].float()
        turn = matrix_to_axis_angle(quaternion_to_matrix(target.q[0].float()) @ quaternion_to_matrix(current.q[0].float()).T)
        if float(torch.linalg.norm(shift)) > 0.01 or float(torch.linalg.norm(turn)) > 0.05:
            return torch.zeros(6)  # a target it is still moving to, not a sag
        return torch.cat([shift / ACTION_SCALE_M, -turn / ROTATION_SCALE_RAD])

    # -- acting --------------------------------------------------------------------------------------

    def move_pose(self, tcp: Pose, target: Pose, gripper: float, gain: float | None = None) -> torch.Tensor:
        """The action that moves the TCP ``gain`` (default: ``self.gain``) of the way to the pose ``target``."""
        return self._action(tcp.p[0].float(), quaternion_to_matrix(tcp.q[0].float()), target.p[0].float(),
                            quaternion_to_matrix(target.q[0].float()), gripper, gain)

    def _action(self, position, rotation, goal, goal_rotation, gripper: float, gain: float | None = None) -> torch.Tensor:
        gain = self.gain if gain is None else gain
        delta = torch.clamp(gain * (goal - position) / ACTION_SCALE_M, -1.0, 1.0)
        turn = gain * matrix_to_axis_angle(goal_rotation @ rotation.T) / ROTATION_SCALE_RAD  # about base-aligned axes
        turn = turn / max(1.0, float(torch.linalg.norm(turn)))
        # ManiSkill scales the rotation action by ``rot_lower`` (-0.1), so an action turns the other way
        return torch.cat([delta, -turn, torch.tensor([gripper])])
