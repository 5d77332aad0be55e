"""ManiSkill tasks crl registers itself, through ManiSkill's own task API (``register_env``).

``TwoRobotPickCubeGoal-v1``: ManiSkill's ``TwoRobotPickCube-v1`` with the goal position observed in
every observation mode. ManiSkill hides the goal sphere from the cameras and observes the goal
(as ``cube_to_goal_pos``) only in state modes, so a policy from pixels and proprio is never told
where to bring the cube: the goal spans 10 x 10 x 30 cm and success needs the cube within 2.5 cm
of it. ``PickCube-v1`` observes ``goal_pos`` in every mode; this does the same. It also reports each
arm's grasp (``is_left_grasped``, ``is_right_grasped``: ManiSkill's contact test) beside ManiSkill's
``is_obj_placed`` and ``is_right_arm_static``, so evaluation's subgoal rates say how far the
hand-over got. Success, reward and everything else are ManiSkill's.

The colour suite's tasks (``Pick<Colour>Cube-v2``, ``Stack<Top>On<Base>-v2``): several coloured cubes,
the instruction names which; see :mod:`crl.envs.color_cubes`.

:func:`register_tasks` runs wherever ManiSkill's tasks are imported (crl's envs, the demo
recorders' worker processes): registration must happen in each process that makes an env.
"""

from __future__ import annotations

from crl.envs.tasks import color_tasks

__all__ = ["register_tasks", "CRL_TASK_IDS"]

#: the gym ids crl registers
CRL_TASK_IDS = ("TwoRobotPickCubeGoal-v1", *(f"{name}-v1" for name in color_tasks()))

_registered = False


def register_tasks() -> None:
    """Import ManiSkill's tasks and register crl's (idempotent). Call after ``configure_vulkan()``."""
    global _registered
    if _registered:
        return
    import mani_skill.envs  # noqa: F401  (registers ManiSkill's tasks)
    from mani_skill.envs.tasks.tabletop.two_robot_pick_cube import TwoRobotPickCube
    from mani_skill.utils.registration import register_env

    @register_env("TwoRobotPickCubeGoal-v1", max_episode_steps=100)
    class TwoRobotPickCubeGoal(TwoRobotPickCube):
        """TwoRobotPickCube-v1 with ``extra/goal_pos`` (the goal sphere's centre) in every observation mode."""

        def _get_obs_extra(self, info: dict):
            return {**super()._get_obs_extra(info), "goal_pos": self.goal_site.pose.p}

        def evaluate(self):
            return {**super().evaluate(), "is_left_grasped": self.left_agent.is_grasping(self.cube),
                    "is_right_grasped": self.right_agent.is_grasping(self.cube)}

    from crl.envs.color_cubes import register_color_tasks

    register_color_tasks()
    _registered = True
