"""Every TensorDict key crl reads or writes, in one place.

Built on TorchRL's VLA schema (:mod:`torchrl.data.vla`), so crl data, policies and losses plug
into TorchRL's own VLA transforms (``ActionChunkTransform``), wrappers and ``BCLoss`` unchanged.
Keys are nested tuples, never dotted strings.
"""

from torchrl.data.vla import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    OBSERVATION_KEY,
    STATE_KEY,
    VLA_ACTION_KEY,
)

#: bool ``[1]``: the task's success condition holds at this step (ManiSkill ``info["success"]``).
SUCCESS_KEY = "success"
#: int64 ``[1]``: the seed ManiSkill drew this episode's initial scene from.
EPISODE_SEED_KEY = "episode_seed"
REWARD_KEY = "reward"
DONE_KEY = "done"
TERMINATED_KEY = "terminated"
TRUNCATED_KEY = "truncated"

__all__ = [
    "ACTION_CHUNK_KEY",
    "ACTION_IS_PAD_KEY",
    "ACTION_KEY",
    "DONE_KEY",
    "EPISODE_SEED_KEY",
    "IMAGE_KEY",
    "INSTRUCTION_KEY",
    "OBSERVATION_KEY",
    "REWARD_KEY",
    "STATE_KEY",
    "SUCCESS_KEY",
    "TERMINATED_KEY",
    "TRUNCATED_KEY",
    "VLA_ACTION_KEY",
]
