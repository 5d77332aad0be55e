"""The correction rounds on the training loop: :class:`DAgger` (see :mod:`crl.correction`)."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Sequence

import torch
from torchrl.data import LazyMemmapStorage
from tqdm import tqdm

from crl import keys
from crl.correction.collect import make_correction_collector
from crl.correction.config import REPLAY_MODES, CorrectionConfig, correction_train_config
from crl.correction.rows import DemoAndCorrectionReplay, collection_phrasings, correction_rows, encode_rows, row_bytes, self_imitation_rows
from crl.data.dataset import DemoDataset
from crl.distributed import Distributed
from crl.envs.tasks import get_suite
from crl.evaluation import format_rates
from crl.experts import ExpertMixer
from crl.modules.policy import make_closed_loop_actor
from crl.objectives import ChunkBCLoss
from crl.training import Callback, Collection, DemoRows, Diagnostics, TrainConfig, Trainer


ROUND_FILE, BUFFER_DIR, TOKEN_DIR = "correction.json", "corrections", "token_buffer"


class DAgger:
    """DAgger rounds on top of a behaviour-cloned ``policy``; see the module docstring.

    Args:
        policy: the policy to correct (its normalisation statistics are kept).
        dataset: the demos (they stay in the buffer).
        cfg: the rounds' settings.
        train_cfg: optimisation settings (batch, weight decay, clip, augmentation); its ``lr`` and
            schedule are replaced by ``cfg.lr``, constant.
        run_dir: checkpoints, the buffer, ``rounds.csv`` and ``correction_curve.png``.
        task: the run's task or suite (its checkpoints are refused by another's run).
        evaluate: ``evaluate(policy, episodes) -> dict`` (``success_rate``, ``subgoal_rates``): on held-out seeds.
        tasks: the tasks collected and labelled (``None``: ``task`` alone); a suite's: each round's frames
            are split evenly over them, one collector per task, every task's episodes taking in turn
            the training phrasings its demos carry, every collector from the same seed (the first scene
            of the run, or of the round it resumed at, shared by the tasks; later ones, in that round and
            the next, follow each env's own sequence: the collectors live for the whole run).
        replay: ``"images"`` or ``"tokens"`` (see the module docstring).
        augment: applied to every sampled batch, demo and correction rows alike (see
            :class:`~crl.training.DemoRows`); rows of tokens pass through it unchanged.
        dist: this process's place in a ``torchrun`` job (see the module docstring).

    Example:
        >>> dagger = DAgger(policy, dataset, CorrectionConfig(rounds=2), TrainConfig(), run_dir="runs/c",
        ...                 task="PickCube", evaluate=lambda p, n: evaluate(p, "PickCube", episodes=n))
        >>> history = dagger.run()
    """

    def __init__(self, policy, dataset: DemoDataset, cfg: CorrectionConfig, train_cfg: TrainConfig, *, run_dir, task: str,
                 evaluate, tasks: Sequence[str] | None = None, logger=None, env_kwargs: dict | None = None, replay: str = "images",
                 augment=None, device: torch.device | str = "cpu", dist: Distributed | None = None):
        if replay not in REPLAY_MODES:
            raise ValueError(f"replay={replay!r}; expected one of {list(REPLAY_MODES)}")
        self.dist = dist or Distributed()
        self.tasks = tuple(tasks) if tasks is not None else get_suite(task)  # a task: itself alone
        cfg.check_processes(self.dist.world_size, train_cfg.strategy, self.tasks)
        self.policy, self.cfg, self.task, self.evaluate_fn, self.mode = policy, cfg, task, evaluate, replay
        self.instructions = dataset.instructions
        self.run_dir = Path(run_dir)
        self.env_kwargs = env_kwargs or {}
        # an instruction given in env_kwargs is every episode's (correction_rows checks the demos carry it)
        self.phrasings = {name: None if "instruction" in self.env_kwargs else collection_phrasings(name, self.instructions)
                          for name in self.tasks}
        if replay == "tokens":  # the encoder is frozen (below): the tokens of a row never go stale
            demos = encode_rows(policy, dataset.data, dataset.instructions)
            scratch = self.run_dir / TOKEN_DIR / (f"rank{self.dist.rank}" if self.dist.enabled else "")
            # scratch space only (a checkpoint holds its own copy of the buffer, loaded on resume), but a
            # LazyMemmapStorage refuses to write over the files a previous run left in it: cleared first
            shutil.rmtree(scratch, ignore_errors=True)
            storage = LazyMemmapStorage(cfg.capacity, scratch_dir=scratch)  # each rank its own files
        else:
            demos, storage = dataset.data, None
        self.replay = DemoAndCorrectionReplay(demos, cfg.capacity, train_cfg.batch_size, seed=cfg.seed, storage=storage,
                                              correction_share=cfg.correction_share)
        self.bytes_per_row = row_bytes(demos.select(*self.replay.keys)[:1])
        tokens = replay == "tokens"
        self.round = 0
        self.rounds: list[dict] = []
        self.started = time.perf_counter()  # wall time counts across resumes: see maybe_resume
        self._collectors, self._iterators, self._mixer = [], [], None
        self._round_info: dict = {}
        # the normalisation statistics are the BC policy's; a curriculum is the BC stage's (the rounds
        # rewrite rows from their start, on their own replay's draws)
        self.trainer = Trainer(
            policy, correction_train_config(train_cfg, cfg), sampler=self.replay, run_dir=self.run_dir,
            losses=ChunkBCLoss(policy.decoder) if tokens else None, frozen=policy.encoder if tokens else None,
            prepare=DemoRows(dataset.instructions, policy.config.cameras, shift=train_cfg.random_shift, augment=augment),
            collect=_RoundCollection(self), callbacks=[Diagnostics(dataset.meta.get("state_columns")), _RoundEnd(self)],
            identity={"task": task, "tasks": list(tasks) if tasks is not None else None}, seed=cfg.seed, logger=logger,
            device=device, dist=self.dist, desc="correction")

    # -- checkpoints: the trainer's, plus the buffer and the round -------------------------------

    def _save_round(self, staging: Path) -> None:
        self.replay.dumps(staging / BUFFER_DIR)
        (staging / ROUND_FILE).write_text(json.dumps({"round": self.round, "replay": self.mode, "rounds": self.rounds}, indent=2))

    def maybe_resume(self) -> bool:
        last = self.trainer.last_checkpoint
        self.trainer.recover_checkpoint()  # before any rank reads it
        if not last.exists():
            return False
        if not (last / ROUND_FILE).is_file():
            raise FileNotFoundError(f"{last} is a checkpoint without {ROUND_FILE}: not a correction run's (use another checkpoint_dir)")
        state = json.loads((last / ROUND_FILE).read_text())
        if state.get("replay", "images") != self.mode:  # checked first: the optimizers of the two differ too
            raise ValueError(f"{last} holds a replay={state.get('replay', 'images')} buffer; this run asks for replay={self.mode} "
                             "(use another checkpoint_dir, or the same replay)")
        if not self.trainer.maybe_resume():
            return False
        self.round, self.rounds = state["round"], state["rounds"]
        self.replay.loads(last / BUFFER_DIR)
        if self.rounds:
            self.started -= self.rounds[-1]["wall_s"]
        print(f"[crl.correct] resumed after round {self.round} with {len(self.replay.corrections)} correction rows", flush=True)
        return True

    # -- the rounds --------------------------------------------------------------------------------

    def run(self) -> list[dict]:
        """The remaining rounds: the loop collects before each round's updates (:class:`_RoundCollection`)
        and evaluates and checkpoints after them (:class:`_RoundEnd`)."""
        if self.round == 0 and not self.rounds and self.cfg.eval_episodes:  # the starting point, for the curve
            self._record(-1, collected=0, expert_share=0.0, collect_s=0.0, train_s=0.0)
        if self.round >= self.cfg.rounds:
            return self.rounds
        rank, world = self.dist.rank, self.dist.world_size
        # this round's beta from the start: the workers of a multi-process collector get the actor as it is now
        if self.cfg.labels == "self":  # the policy alone, re-planning as it is evaluated
            actor = make_closed_loop_actor(self.policy, self.trainer.cfg.replan_interval)
        else:
            self._mixer = ExpertMixer(self.cfg.beta_at(self.round), seed=self.cfg.seed + self.round + 1000 * rank)
            actor = ExpertMixer.chunked_actor(self.policy, self._mixer, self.trainer.cfg.replan_interval)
        # correction seeds: from 0 up, far below the evaluation's; each rank starts its own sequence; a suite's
        # tasks the same one
        shares = self.cfg.task_shares(world, len(self.tasks))
        # frames_per_round=0: no collector, every round trains on the demos alone (the same steps, rate and
        # evaluations as a correction run: what continued training does without correction data)
        self._collectors = [make_correction_collector(name, self.policy, actor, self.env_kwargs, frames_per_batch=share,
                                                      total_frames=share * (self.cfg.rounds - self.round),
                                                      collectors=self.cfg.collectors, backend=self.cfg.collector,
                                                      launcher=self.cfg.launcher, slurm=self.cfg.slurm,
                                                      seed=self.cfg.seed + 1000 * self.round + rank, instructions=self.phrasings[name],
                                                      expert=self.cfg.labels == "expert")
                            for name, share in zip(self.tasks, shares)] if self.cfg.frames_per_round else []
        try:
            self._iterators = [iter(collector) for collector in self._collectors]
            self.trainer.run()
        finally:
            for collector in self._collectors:
                collector.shutdown()
            self._collectors, self._iterators = [], []
        return self.rounds

    def _collect(self) -> None:
        """A round's collection: every task's share through its collector, labelled, into the buffer."""
        if self._mixer is not None:
            self._mixer.beta = self.cfg.beta_at(self.round)
        self.policy.eval()
        start = time.perf_counter()
        collected, expert_share = 0, 0.0
        if self._collectors:
            if self.cfg.collectors > 1 or self.cfg.collector == "distributed":  # the workers' copies: this round's weights and beta
                for collector in self._collectors:
                    collector.update_policy_weights_()
            batches = [next(iterator) for iterator in self._iterators]  # each task's share, in turn
            if self.cfg.labels == "self":
                rows = torch.cat([self_imitation_rows(batch, self.policy.config.cameras, self.policy.config.chunk_size, self.instructions)
                                  for batch in batches])
            else:
                rows = torch.cat([correction_rows(batch, self.policy.config.cameras, self.instructions) for batch in batches])
            if self.mode == "tokens" and rows.shape[0]:
                rows = encode_rows(self.policy, rows, self.instructions)
            rows = self.dist.gather(rows)  # every rank's share, in rank order, on every rank
            if rows.shape[0]:  # self-imitation: a round without a success adds nothing
                self.replay.extend(rows)
            collected = rows.shape[0]
            if self.cfg.labels == "expert":
                acted = torch.cat([batch.get(keys.EXPERT_ACTED_KEY).reshape(-1).float() for batch in batches])
                expert_share = self.dist.mean(float(acted.mean()))
        self._round_info = dict(collected=collected, expert_share=expert_share, collect_s=time.perf_counter() - start,
                                train_start=time.perf_counter())
        self.round += 1

    def _end_round(self) -> None:
        """After a round's updates: evaluate and record it, then checkpoint (policy, optimizer, RNG, buffer, records)."""
        info = dict(self._round_info)
        train_s = time.perf_counter() - info.pop("train_start")
        self._record(self.round - 1, **info, train_s=train_s)
        if self.dist.is_main:
            self.trainer.save_checkpoint()

    def _record(self, round_: int, **info) -> None:
        start = time.perf_counter()
        evaluates = self.cfg.eval_episodes and self.dist.is_main  # the other ranks wait at the next collective
        result = self.evaluate_fn(self.trainer.evaluation_policy(), self.cfg.eval_episodes) if evaluates else None
        row = {"round": round_ + 1, "beta": self.cfg.beta_at(round_) if round_ >= 0 else None,
               "buffer_corrections": len(self.replay.corrections), "buffer_demos": len(self.replay.demos),
               "step": self.trainer.step, **info, "eval_s": time.perf_counter() - start,
               "wall_s": time.perf_counter() - self.started}
        if result is not None:
            row.update(success_rate=result["success_rate"], subgoal_rates=result["subgoal_rates"])
            if result.get("seeds"):  # crl.evaluation's results name them; a caller's own evaluate may not
                row["eval_seeds"] = [min(result["seeds"]), max(result["seeds"])]
        self.rounds.append(row)
        if self.trainer.logger is not None:
            for name in ("success_rate", "buffer_corrections", "expert_share", "collect_s", "train_s"):
                if isinstance(row.get(name), (int, float)):
                    self.trainer.logger.log_scalar(f"correct/{name}", row[name], step=row["round"])
        if not self.dist.is_main:
            return
        tqdm.write(f"[crl.correct] round {row['round']}: "
                   + (f"success {row['success_rate']:.0%} ({format_rates(row['subgoal_rates'])}), " if result else "")
                   + f"{row['buffer_corrections']} correction rows, expert acted {info['expert_share']:.0%}, "
                   f"collect {info['collect_s']:.0f} s, train {info['train_s']:.0f} s")


class _RoundCollection(Collection):
    """The loop's collection step: before the first update of each round."""

    def __init__(self, dagger: DAgger):
        self.dagger, self.every = dagger, dagger.cfg.steps_per_round

    def __call__(self, trainer: Trainer) -> None:
        self.dagger._collect()


class _RoundEnd(Callback):
    """After the last update of each round: its record and checkpoint (the buffer and round saved beside)."""

    def __init__(self, dagger: DAgger):
        self.dagger = dagger

    def after_update(self, trainer: Trainer) -> None:
        if trainer.step % self.dagger.cfg.steps_per_round == 0:
            self.dagger._end_round()

    def extras(self):
        return [self.dagger._save_round]
