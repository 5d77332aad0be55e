"""Behaviour cloning as the training loop: a demo buffer, the chunk L1 loss, and the callbacks of a run.

:func:`behaviour_cloning_trainer` composes :class:`~crl.training.loop.Trainer` from

- the demo rows in a TorchRL ``ReplayBuffer`` (uniform, or the curriculum's first-steps oversampling);
- :class:`DemoRows`, which gives each sampled row its instruction as text, rewrites rows (the
  curriculum's recolouring, synonyms, word dropout) and shifts frames (DrQ's random shift);
- :class:`~crl.objectives.ChunkBCLoss`;
- the callbacks :class:`~crl.training.diagnostics.Diagnostics`, :class:`InstructionCheck`,
  :class:`FirstStepsCurriculum`, :class:`Validation`, :class:`Checkpoints` and :class:`KeepPolicy`.

The correction phase (:mod:`crl.correction`) reuses :class:`DemoRows`, the diagnostics and the loop
with its own sampler, collection step and round callback.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import torch
from tensordict import NonTensorStack, TensorDictBase
from torchrl.data import RandomSampler, ReplayBuffer, TensorStorage
from tqdm import tqdm

from crl import keys
from crl.data.dataset import DemoDataset
from crl.data.instructions import instruction_variants
from crl.data.samplers import WeightedSampler, first_steps_weights
from crl.evaluation import format_rates
from crl.modules.policy import CompressorVLAPolicy
from crl.training.config import FIRST_STEPS_UNTIL_WORDS, CurriculumConfig, TrainConfig
from crl.training.diagnostics import Diagnostics
from crl.training.loop import Callback, Trainer

__all__ = ["behaviour_cloning_trainer", "DemoRows", "random_shift", "FirstStepsCurriculum", "InstructionCheck", "Validation",
           "Checkpoints", "KeepPolicy", "KEPT_DIR", "INSTRUCTION_CHECK_ROWS"]

KEPT_DIR = "steps"  # train.keep_every: <run_dir>/steps/step-<N>/
INSTRUCTION_CHECK_ROWS = 5  # log rows whose instruction_effect the check and the curriculum's switch average

Augment = Callable[[TensorDictBase, torch.Generator], TensorDictBase]


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Pad by replicating edges, then crop back at a random offset per image. (B, 3, H, W) uint8."""
    if pad <= 0:
        return images
    batch, _, height, width = images.shape
    padded = torch.nn.functional.pad(images.float(), (pad,) * 4, mode="replicate").to(images.dtype)
    dx = torch.randint(0, 2 * pad + 1, (batch,), generator=generator).tolist()
    dy = torch.randint(0, 2 * pad + 1, (batch,), generator=generator).tolist()
    return torch.stack([padded[i, :, y : y + height, x : x + width] for i, (x, y) in enumerate(zip(dx, dy))])


class DemoRows:
    """The loop's ``prepare`` for demo-shaped rows: each row's instruction as text (its
    ``instruction_id`` into ``instructions``; rows without ids take ``instructions[0]``), then
    ``augment(batch, generator)`` from step ``augment_from`` on (frames and words rewritten together,
    e.g. :class:`~crl.data.recolour.CubeRecolour`), then a random shift of ``shift`` pixels on every
    camera's frames (rows of visual tokens have none). Its draws come from the trainer's generator,
    so a resumed run repeats them."""

    def __init__(self, instructions: Sequence[str], cameras: Sequence[str], *, shift: int = 0, augment: Augment | None = None,
                 augment_from: int = 0):
        self.instructions, self.cameras, self.shift = list(instructions), list(cameras), shift
        self.augment, self.augment_from = augment, augment_from

    def __call__(self, batch: TensorDictBase, trainer: Trainer) -> TensorDictBase:
        if keys.INSTRUCTION_ID_KEY in batch.keys():  # each row its own instruction
            texts = [self.instructions[i] for i in batch.get(keys.INSTRUCTION_ID_KEY).reshape(-1).tolist()]
            batch.set(keys.INSTRUCTION_KEY, NonTensorStack.from_list(texts))
        else:  # a buffer of rows without ids (e.g. a user's own): the dataset's instruction
            batch.set_non_tensor(keys.INSTRUCTION_KEY, self.instructions[0])
        if self.augment is not None and trainer.step >= self.augment_from:  # frames and words, before the shift
            batch = self.augment(batch, trainer.generator)
        for camera in self.cameras:
            key = (*keys.IMAGE_KEY, camera)
            if key in batch.keys(True):  # rows of visual tokens have no frames to shift
                batch.set(key, random_shift(batch.get(key), self.shift, trainer.generator))
        return batch


def recent_instruction_effect(history: list[dict]) -> float | None:
    """The mean ``instruction_effect`` of the last 5 log rows that measured one (``None``: none did)."""
    effects = [row["instruction_effect"] for row in history if "instruction_effect" in row][-INSTRUCTION_CHECK_ROWS:]
    return sum(effects) / len(effects) if effects else None


def demo_sampler(dataset: DemoDataset, share: float, first_steps: int):
    """Uniform over the demo rows, or the rows of each demo's first ``first_steps`` steps drawn with
    that ``share``: where only the instruction says which way to go (the colour suite)."""
    if not share:
        return RandomSampler()
    if "step" not in dataset.data.keys():
        raise ValueError("curriculum.first_steps_share needs each row's step in its demo (the demo caches' 'step'); these rows have none")
    return WeightedSampler(first_steps_weights(dataset.data["step"], first_steps, share))


class FirstStepsCurriculum(Callback):
    """``curriculum.first_steps_share`` until ``curriculum.first_steps_until``: a step, or ``"instruction"``
    (once the recent ``instruction_effect`` reaches ``instruction_check_min``: rank 0's verdict for every
    rank, logged as a ``first_steps_share`` row that a resume reads back); from then on the demo buffer
    draws with ``first_steps_after`` (0: uniformly)."""

    def __init__(self, buffer: ReplayBuffer, dataset: DemoDataset, cfg: CurriculumConfig):
        self.buffer, self.dataset, self.cfg = buffer, dataset, cfg
        self.until = cfg.first_steps_until
        if self.until == FIRST_STEPS_UNTIL_WORDS and len(set(dataset.instructions)) < 2:
            raise ValueError(f"curriculum.first_steps_until={FIRST_STEPS_UNTIL_WORDS!r} ends the first-steps share once the policy "
                             f"uses the words, which rows of one instruction ({dataset.instructions[0]!r}) cannot show: give a step, "
                             "or train on a multi-instruction suite (env=ColorSuite)")

    def switch(self) -> None:
        self.buffer.set_sampler(demo_sampler(self.dataset, self.cfg.first_steps_after, self.cfg.first_steps))
        self.until = None

    def _words_in_use(self, trainer: Trainer) -> bool:
        effect = recent_instruction_effect(trainer.history) if trainer.dist.is_main else None
        return trainer.dist.mean(float(effect is not None and effect >= self.cfg.instruction_check_min)) > 0

    def after_update(self, trainer: Trainer) -> None:
        if isinstance(self.until, int) and trainer.step >= self.until:
            self.switch()
        elif self.until == FIRST_STEPS_UNTIL_WORDS and trainer.logs_now and self._words_in_use(trainer):
            if trainer.dist.is_main:  # the switch in the history, for the curves and a resume
                trainer.log({"step": trainer.step, "first_steps_share": self.cfg.first_steps_after})
                tqdm.write(f"[crl.train] step {trainer.step}: the policy uses the words (instruction_effect "
                           f"{recent_instruction_effect(trainer.history):.3f}); first-steps share {self.cfg.first_steps_share} -> "
                           f"{self.cfg.first_steps_after} (curriculum.first_steps_after)")
            self.switch()

    def on_resume(self, trainer: Trainer) -> None:
        if isinstance(self.until, int) and trainer.step >= self.until:
            self.switch()
        elif self.until == FIRST_STEPS_UNTIL_WORDS and any("first_steps_share" in row for row in trainer.history):
            self.switch()  # the run had switched before this checkpoint


class InstructionCheck(Callback):
    """``curriculum.instruction_check_at``: at the log row reaching that step, is the policy using the
    words yet? The mean ``instruction_effect`` of the last 5 log rows against ``instruction_check_min``;
    a warning when not, and the verdict logged as ``instruction_check`` (1 passed, 0 not)."""

    def __init__(self, at: int, minimum: float):
        self.at, self.minimum = at, minimum

    def check(self, trainer: Trainer) -> bool | None:
        """The verdict now (``None`` where no row measured an effect), logged and warned about."""
        mean = recent_instruction_effect(trainer.history)
        if mean is None:
            return None
        passed = mean >= self.minimum
        trainer.log({"step": trainer.step, "instruction_check": float(passed)})
        if not passed:
            tqdm.write(f"[crl.train] warning: at step {trainer.step} the policy still ignores the instruction (instruction_effect "
                       f"{mean:.3f} over the last {INSTRUCTION_CHECK_ROWS} log rows, below curriculum.instruction_check_min="
                       f"{self.minimum}): this run may be on the plateau where the words are never used (docs/instructions.md: "
                       "compressor.query_norm=true with a larger curriculum.first_steps_share takes runs off it)")
        return passed

    def after_update(self, trainer: Trainer) -> None:
        if trainer.dist.is_main and trainer.logs_now and trainer.step - trainer.cfg.log_every < self.at <= trainer.step:
            self.check(trainer)


class Validation(Callback):
    """Closed-loop success every ``every`` steps and at the last one: ``evaluate(policy, episodes, seed)``
    (e.g. :func:`crl.evaluation.validation`) on the policy evaluation runs (the moving average where
    there is one), logged as ``eval_success`` and ``eval_<subgoal>``. Rank 0 evaluates (under fsdp
    every rank joins the gather of the weights)."""

    def __init__(self, evaluate: Callable[..., dict], *, every: int, episodes: int, seed: int):
        self.evaluate, self.every, self.episodes, self.seed = evaluate, every, episodes, seed

    def after_update(self, trainer: Trainer) -> None:
        if not (trainer.step % self.every == 0 or trainer.step == trainer.cfg.steps):
            return
        main = trainer.dist.is_main
        policy = trainer.evaluation_policy() if main or trainer.fsdp else None  # fsdp: every rank gathers
        if not main:
            return
        result = self.evaluate(policy, self.episodes, self.seed)
        del policy  # fsdp: the unsharded copy, freed before training goes on
        subgoals = {k: v for k, v in result["subgoal_rates"].items() if k != "success"}
        trainer.log({"step": trainer.step, "eval_success": result["success_rate"], **{f"eval_{k}": v for k, v in subgoals.items()}})
        tqdm.write(f"[crl.train] step {trainer.step}: success {result['success_rate']:.0%} over {result['episodes']} "
                   f"validation episodes (seeds {min(result['seeds'])}..{max(result['seeds'])})"
                   + (f" (reached: {format_rates(subgoals)})" if subgoals else ""))
        trainer.restart_clock()


class Checkpoints(Callback):
    """``last/`` every ``every`` steps and at the run's last step (rank 0; every rank under fsdp)."""

    def __init__(self, every: int):
        self.every = every

    def after_update(self, trainer: Trainer) -> None:
        if (trainer.dist.is_main or trainer.fsdp) and (trainer.step % self.every == 0 or trainer.step == trainer.cfg.steps):
            trainer.save_checkpoint()


class KeepPolicy(Callback):
    """``train.keep_every``: the policy evaluation would run, every ``every`` steps, in
    ``<run_dir>/steps/step-<N>/`` (a policy directory: ``from_pretrained``, ``rollout_eval.py
    checkpoint=...`` and the benchmarks read it), written atomically, for measuring a run along its way."""

    def __init__(self, every: int):
        self.every = every

    @staticmethod
    def directory(run_dir: Path, step: int) -> Path:
        return Path(run_dir) / KEPT_DIR / f"step-{step}"

    def after_update(self, trainer: Trainer) -> None:
        if trainer.step % self.every == 0 and (trainer.dist.is_main or trainer.fsdp):
            policy = trainer.evaluation_policy()
            if policy is not None:
                policy.model.save_pretrained(self.directory(trainer.run_dir, trainer.step))


def behaviour_cloning_trainer(policy: CompressorVLAPolicy, dataset: DemoDataset, cfg: TrainConfig, *, run_dir, task: str,
                              tasks: Sequence[str] | None = None, seed: int = 0, logger=None,
                              evaluate: Callable[..., dict] | None = None, curriculum: CurriculumConfig | None = None,
                              augment: Augment | None = None, device: torch.device | str = "cpu", dist=None) -> Trainer:
    """The loop that clones ``dataset``'s demos into ``policy``.

    Sets the policy's normalisation from the dataset and fits a text encoder's standardisation on
    every phrasing the batches can show (the synonyms ``augment`` writes too), then trains with
    :class:`~crl.objectives.ChunkBCLoss` on the demo buffer.

    Args:
        task, tasks: the run's task or suite and the suite's tasks trained on; a resume must match them.
        evaluate: ``evaluate(policy, episodes, seed) -> dict`` for the in-training validation every
            ``cfg.eval_every`` steps (``cfg.eval_episodes`` episodes from ``cfg.eval_seed``; see
            :func:`crl.evaluation.validation`); ``None`` or ``cfg.eval_episodes=0``: none.
        curriculum: the demo curriculum (``None``: uniform rows, as they are).
        augment: ``augment(batch, generator) -> batch`` from ``curriculum.recolour_from`` on (see :class:`DemoRows`).

    Example:
        >>> trainer = behaviour_cloning_trainer(policy, dataset, TrainConfig(steps=100), run_dir="runs/x", task="PickCube")
        >>> trainer.maybe_resume(); summary = trainer.run()
    """
    curriculum = (curriculum or CurriculumConfig()).check(cfg.steps)
    if curriculum.first_steps_until == FIRST_STEPS_UNTIL_WORDS and cfg.strategy == "fsdp" and dist is not None and dist.enabled:
        raise ValueError(f"curriculum.first_steps_until={FIRST_STEPS_UNTIL_WORDS!r} waits for the logged instruction_effect, which "
                         "train.strategy=fsdp does not measure (crl.training.diagnostics): give a step, or train.strategy=ddp")
    policy.model.set_normalization(**dataset.stats)
    policy.model.fit_instruction_standardisation(instruction_variants(dataset.instructions, augment))
    buffer = ReplayBuffer(storage=TensorStorage(dataset.data), batch_size=cfg.batch_size,
                          sampler=demo_sampler(dataset, curriculum.first_steps_share, curriculum.first_steps))
    callbacks: list[Callback] = [Diagnostics(dataset.meta.get("state_columns"))]
    if curriculum.instruction_check_at is not None:
        callbacks.append(InstructionCheck(curriculum.instruction_check_at, curriculum.instruction_check_min))
    if curriculum.first_steps_share and curriculum.first_steps_until is not None:
        callbacks.append(FirstStepsCurriculum(buffer, dataset, curriculum))
    if evaluate is not None and cfg.eval_episodes:
        callbacks.append(Validation(evaluate, every=cfg.eval_every, episodes=cfg.eval_episodes, seed=cfg.eval_seed))
    callbacks.append(Checkpoints(cfg.checkpoint_every))
    if cfg.keep_every:
        callbacks.append(KeepPolicy(cfg.keep_every))
    prepare = DemoRows(dataset.instructions, policy.config.cameras, shift=cfg.random_shift, augment=augment,
                       augment_from=curriculum.recolour_from)
    identity = {"task": task, "tasks": list(tasks) if tasks is not None else None}
    return Trainer(policy, cfg, sampler=buffer, prepare=prepare, callbacks=callbacks, run_dir=run_dir, identity=identity,
                   seed=seed, logger=logger, device=device, dist=dist, desc="behaviour cloning")
