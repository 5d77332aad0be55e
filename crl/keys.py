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
#: int64 ``[]`` per row: which of the dataset's instructions (``DemoDataset.instructions``) a
#: training row was recorded under; buffers store the id, the trainer hands the policy the text.
INSTRUCTION_ID_KEY = "instruction_id"
#: float ``[T, D]``: compressed visual tokens in the LLM width, all cameras (the policy encoder's
#: output and the decoder's input; what replay buffers store to train the decoder alone).
VISUAL_TOKENS_KEY = ("vla_observation", "visual_tokens")
#: float ``[cameras, k, N]``: STC attention of each global query over the patch grid.
STC_ATTENTION_KEY = ("vla_observation", "stc_attention")
#: float ``[cameras, windows, w*w]``: SRC attention of each window's query over its tokens.
SRC_ATTENTION_KEY = ("vla_observation", "src_attention")
#: float ``[chunk, action_dim]``: the predicted chunk in normalised units (what the BC loss compares).
ACTION_CHUNK_NORMALIZED_KEY = (VLA_ACTION_KEY, "chunk_normalized")
#: float ``[chunk, action_dim]``: the privileged expert's chunk from the state this observation was taken in
#: (env units; :class:`crl.experts.ExpertLabels`), the DAgger label.
EXPERT_CHUNK_KEY = ("expert", "chunk")
#: bool ``[chunk]``: steps of the expert's chunk after it reached success (padding, excluded from the loss).
EXPERT_IS_PAD_KEY = ("expert", "action_is_pad")
#: bool ``[1]``: the executed action came from the expert's chunk (beta-mixing), not the policy's.
EXPERT_ACTED_KEY = ("expert", "acted")
#: bool ``[chunk, 1]``: the same for every step of the chunk being executed (what a chunked actor slices).
EXPERT_ACTED_CHUNK_KEY = ("expert", "acted_chunk")
#: bool ``[1]`` on a sampled replay batch: the row was drawn from the demos, not the online rows (statistics split by it).
DEMO_ROW_KEY = "demo_row"
REWARD_KEY = "reward"
DONE_KEY = "done"
TERMINATED_KEY = "terminated"
TRUNCATED_KEY = "truncated"

__all__ = [
    "ACTION_CHUNK_KEY",
    "ACTION_CHUNK_NORMALIZED_KEY",
    "SRC_ATTENTION_KEY",
    "STC_ATTENTION_KEY",
    "VISUAL_TOKENS_KEY",
    "ACTION_IS_PAD_KEY",
    "ACTION_KEY",
    "DEMO_ROW_KEY",
    "DONE_KEY",
    "EPISODE_SEED_KEY",
    "EXPERT_ACTED_CHUNK_KEY",
    "EXPERT_ACTED_KEY",
    "EXPERT_CHUNK_KEY",
    "EXPERT_IS_PAD_KEY",
    "IMAGE_KEY",
    "INSTRUCTION_ID_KEY",
    "INSTRUCTION_KEY",
    "OBSERVATION_KEY",
    "REWARD_KEY",
    "STATE_KEY",
    "SUCCESS_KEY",
    "TERMINATED_KEY",
    "TRUNCATED_KEY",
    "VLA_ACTION_KEY",
]
