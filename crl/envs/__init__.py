"""ManiSkill3 tasks on the CPU simulator as TorchRL envs."""

from crl.envs.maniskill import OBS_MODES, ManiSkillEnv, ManiSkillWrapper, env_from_config, make_env
from crl.envs.tasks import TASKS, TaskSpec, get_task
from crl.envs.vulkan import configure_vulkan
from crl.envs.configs import register_env_configs

register_env_configs()  # env=<Name> for every task and suite (configs/env/task.yaml with its id)

__all__ = ["OBS_MODES", "ManiSkillEnv", "ManiSkillWrapper", "make_env", "env_from_config", "TASKS", "TaskSpec", "get_task", "configure_vulkan"]
