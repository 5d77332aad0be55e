"""What a correction round adds to the buffer: the rows of a collected batch (the expert's chunk or the policy's
own as target), their compressed tokens for token replay, and the buffer over demos and corrections."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer, TensorStorage

from crl import keys
from crl.data.dataset import instruction_ids
from crl.envs import get_task
from crl.modules.policy import instruction_list


class DemoAndCorrectionReplay:
    """Samples over the demo rows and the correction rows: uniformly, as one buffer over both would, or
    a fixed share of every batch from the corrections; two TorchRL buffers underneath so that capacity
    evicts corrections only.

    Args:
        demos: the demo rows (a :class:`~crl.data.dataset.DemoDataset`'s ``data``).
        capacity: correction rows kept; older ones are overwritten first (TorchRL's round-robin writer).
        batch_size: rows per :meth:`sample`.
        correction_share: ``None``: each row of a batch is a correction with probability (correction
            rows / all rows), so corrections gain weight as rounds add them (a collected row is every
            env step, a demo row every ``data.frame_stride``-th); a number: each row is a correction
            with that probability whenever there are corrections (RLPD samples half and half).
    """

    def __init__(self, demos: TensorDictBase, capacity: int, batch_size: int, *, seed: int = 0, storage=None,
                 correction_share: float | None = None):
        self.keys = [k for k in demos.keys(True, True) if k not in ("episode", "step")]
        self.demos = ReplayBuffer(storage=TensorStorage(demos.select(*self.keys)), sampler=RandomSampler())
        self.corrections = ReplayBuffer(storage=storage if storage is not None else LazyTensorStorage(capacity),
                                        sampler=RandomSampler())
        self.batch_size, self.correction_share = batch_size, correction_share
        self.generator = torch.Generator().manual_seed(seed)

    def __len__(self) -> int:
        return len(self.demos) + len(self.corrections)

    def extend(self, rows: TensorDictBase) -> None:
        missing = [k for k in self.keys if k not in rows.keys(True, True)]
        if missing:
            raise KeyError(f"correction rows lack {missing}; they need the demo rows' keys {self.keys}")
        self.corrections.extend(rows.select(*self.keys))

    def sample(self) -> TensorDictBase:
        n_corr = len(self.corrections)
        share = n_corr / len(self) if self.correction_share is None else self.correction_share
        from_corrections = int(torch.binomial(torch.tensor(float(self.batch_size)), torch.tensor(share),
                                              generator=self.generator)) if n_corr else 0
        parts = [self.demos.sample(self.batch_size - from_corrections)] if from_corrections < self.batch_size else []
        if from_corrections:
            parts.append(self.corrections.sample(from_corrections))
        return torch.cat(parts) if len(parts) > 1 else parts[0]

    def dumps(self, path: Path) -> None:
        if len(self.corrections):
            self.corrections.dumps(path)
        else:  # nothing collected yet (correct.frames_per_round=0): TorchRL cannot save an empty storage
            Path(path).mkdir(parents=True, exist_ok=True)

    def loads(self, path: Path) -> None:
        if any(Path(path).iterdir()):
            self.corrections.loads(path)


def correction_rows(batch: TensorDictBase, cameras, instructions: Sequence[str] | None = None) -> TensorDictBase:
    """Collected steps as training rows in the demo layout: the observation, and the expert's chunk
    for that observation as the target (``("vla_action", "chunk")``, ``action_is_pad``). With
    ``instructions`` (the dataset's list), each row also gets the id of the instruction it was
    collected under (``instruction_id``), as the demo rows carry it."""
    batch = batch.reshape(-1)
    rows = _observation_rows(batch, cameras, instructions)
    rows[keys.ACTION_CHUNK_KEY] = batch.get(keys.EXPERT_CHUNK_KEY)
    rows[keys.ACTION_IS_PAD_KEY] = batch.get(keys.EXPERT_IS_PAD_KEY)
    return rows


def self_imitation_rows(batch: TensorDictBase, cameras, chunk_size: int, instructions: Sequence[str] | None = None) -> TensorDictBase:
    """The steps of the episodes that ended in success within ``batch`` (a collector's ``[T]`` or ``[workers, T]``) as
    training rows in the demo layout, each step's target the chunk of actions the policy executed from there on
    (TorchRL's ``ActionChunkTransform`` over the episode's steps, padded past its end as demo rows are). Steps of
    episodes that failed, or that are still running at the batch's end, give no rows; an episode that began in the
    previous batch gives the steps this batch holds."""
    from torchrl.envs.transforms import ActionChunkTransform

    if batch.ndim == 1:
        batch = batch.unsqueeze(0)
    chunker = ActionChunkTransform(chunk_size)
    parts = []
    for worker in batch.unbind(0):  # one worker's steps in time order: each episode a contiguous run of traj_ids
        actions = worker.get(keys.ACTION_KEY)
        chunk = torch.zeros(*actions.shape[:1], chunk_size, *actions.shape[1:], dtype=actions.dtype)
        is_pad = torch.ones(actions.shape[0], chunk_size, dtype=torch.bool)
        keep = torch.zeros(actions.shape[0], dtype=torch.bool)
        trajectory = worker.get(("collector", "traj_ids")).reshape(-1)
        ended = (worker.get(("next", keys.DONE_KEY)) & worker.get(("next", keys.SUCCESS_KEY))).reshape(-1)
        for t in torch.unique(trajectory).tolist():
            steps = (trajectory == t).nonzero().squeeze(-1)
            if not ended[steps[-1]]:
                continue
            chunked = chunker(TensorDict({keys.ACTION_KEY: actions[steps]}, batch_size=[steps.numel()]))
            chunk[steps], is_pad[steps], keep[steps] = chunked[keys.ACTION_CHUNK_KEY], chunked[keys.ACTION_IS_PAD_KEY], True
        rows = _observation_rows(worker, cameras, instructions)
        rows[keys.ACTION_CHUNK_KEY], rows[keys.ACTION_IS_PAD_KEY] = chunk, is_pad
        parts.append(rows[keep])
    return torch.cat(parts)


def _observation_rows(batch: TensorDictBase, cameras, instructions: Sequence[str] | None) -> TensorDict:
    rows = {(*keys.IMAGE_KEY, c): batch.get((*keys.IMAGE_KEY, c)) for c in cameras}
    rows[keys.STATE_KEY] = batch.get(keys.STATE_KEY)
    if instructions is not None:
        rows[keys.INSTRUCTION_ID_KEY] = instruction_ids(row_instructions(batch), instructions)
    return TensorDict(rows, batch_size=batch.batch_size)


def row_instructions(rows: TensorDictBase) -> list[str]:
    """The instruction of each row of a flat TensorDict (one shared string or one per row)."""
    return instruction_list(rows[keys.INSTRUCTION_KEY], rows.shape[0])


def encode_rows(policy, rows: TensorDictBase, instructions: str | Sequence[str], *, batch_size: int = 256) -> TensorDictBase:
    """``rows`` with their frames replaced by the encoder's compressed visual tokens (no gradient,
    eval mode): what a token replay buffer stores. Every other entry is kept.

    ``instructions``: one instruction for every row, or the dataset's list, indexed by each row's
    ``instruction_id`` (the SRC / STC guidance differs per instruction, so the tokens do too)."""
    image_keys = [(*keys.IMAGE_KEY, c) for c in policy.config.cameras]
    encoder, was_training = policy.encoder, policy.encoder.training
    encoder.eval()
    parts = []
    try:
        with torch.no_grad():
            for start in range(0, rows.shape[0], batch_size):
                part = rows[start : start + batch_size].copy()
                if isinstance(instructions, str):
                    part.set_non_tensor(keys.INSTRUCTION_KEY, instructions)
                else:
                    ids = part.get(keys.INSTRUCTION_ID_KEY).tolist()
                    part.set(keys.INSTRUCTION_KEY, NonTensorStack.from_list([instructions[i] for i in ids]))
                parts.append(encoder(part).exclude(*image_keys, keys.INSTRUCTION_KEY).cpu())  # buffers live on the CPU
    finally:
        encoder.train(was_training)
    return torch.cat(parts)


def collection_phrasings(task: str, instructions: Sequence[str]) -> tuple[str, ...] | None:
    """The phrasings a task's correction episodes take in turn: its training phrasings among
    ``instructions`` (the dataset's list, every phrasing of its tasks: demo ``i`` of a task carries
    phrasing ``i mod n``, so with as many demos as phrasings every one is trained on), so that each
    collected row has an instruction id the buffer knows; ``None`` (the env's own instruction) where
    the list has none of them, which :func:`correction_rows` then refuses, naming it."""
    phrasings = tuple(text for text in get_task(task).phrasings("train") if text in instructions)
    return phrasings or None


def row_bytes(rows: TensorDictBase) -> int:
    """Bytes one row of ``rows`` occupies in a buffer (every tensor entry)."""
    return sum(t[0].numel() * t.element_size() for t in rows.values(True, True))
