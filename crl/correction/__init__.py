"""Closed-loop correction (DAgger): the policy acts, the expert labels the states it reaches, the policy
trains on demos plus those labels.

One round:

1. a TorchRL ``Collector`` runs the current policy in the task's env, beta-mixed with the expert
   (:class:`~crl.experts.ExpertMixer`: with probability beta a chunk is the expert's), and the
   env's :class:`~crl.experts.ExpertLabels` transform writes the expert's chunk for every visited
   state, whoever acted;
2. those states, with the expert's chunks as targets, join a replay buffer beside the demos
   (:class:`DemoAndCorrectionReplay`: uniform over both; the corrections evict their oldest rows
   at capacity, the demos stay);
3. the policy trains ``steps_per_round`` steps (the training loop, :class:`~crl.training.Trainer`, with
   behaviour cloning's loss and checkpoints), then is evaluated on held-out seeds. With ``ema_decay > 0``
   the trainer also keeps a moving average of the weights: the rounds evaluate and publish the
   average, while the iterate trains and collects the next round.

With ``labels="self"`` (``correct.labels=self``) the same rounds are *filtered self-imitation*, the control that
asks whether the expert's labels are what helps: the policy acts alone (beta 0), the env has no expert,
and only the episodes that ended in success within a round's batch become rows, each step's target the
chunk of actions the policy executed from there (:func:`self_imitation_rows`).

Every round ends in one atomic checkpoint (policy, optimizer, scheduler, RNG, the correction
buffer and the round reached), so an interrupted run resumes at the last completed round with
every row collected in completed rounds (a round cut short is collected and trained again).

Under ``torchrun`` every rank collects its share of a round (``frames_per_round / world_size``
steps, in its own simulators, from its own seeds); the shares are gathered in rank order so that
every rank extends an identical buffer, then the ranks train data-parallel as in behaviour cloning
(each on its slice of the same global batch). Rank 0 alone evaluates, logs and checkpoints; a
restarted job resumes every rank from rank 0's checkpoint and buffer.

What the buffer holds (``replay``):

- ``"images"``: frames, state and targets; the whole policy trains (with random-shift augmentation).
- ``"tokens"``: the encoder (vision tower, compressor, projector, instruction embeddings) is frozen
  and each row holds its compressed visual tokens (``("vla_observation", "visual_tokens")``) instead
  of frames, in a TorchRL ``LazyMemmapStorage`` on disk under the run directory; the decoder (LLM,
  proprio projector, action queries and head) trains from them without running the vision tower.

The loss is the trainer's (``ChunkBCLoss``, on the decoder alone for tokens), the collector and the
buffer are TorchRL's: a later phase can swap the loss (e.g. ``ClipPPOLoss`` over a stochastic head
on the decoder) without touching them.


The package: :mod:`~crl.correction.config` (``correct.*``), :mod:`~crl.correction.rows` (the rows a round adds and
the buffer), :mod:`~crl.correction.collect` (envs and collectors), :mod:`~crl.correction.dagger` (the rounds on the
training loop) and :mod:`~crl.correction.rounds` (the run's record).
"""

from crl.correction.collect import correction_env_factory, make_correction_collector, make_correction_env
from crl.correction.config import (COLLECTOR_BACKENDS, DISTRIBUTED_ONE_INSTRUCTION, DISTRIBUTED_UNDER_TORCHRUN, FSDP_REFUSED, LABELS,
                                   LAUNCHERS, REPLAY_MODES, WORKER_SEED_STRIDE, CorrectionConfig, correction_train_config)
from crl.correction.dagger import BUFFER_DIR, ROUND_FILE, TOKEN_DIR, DAgger
from crl.correction.rounds import plot_rounds, round_curves, round_success_label, write_rounds_csv
from crl.correction.rows import (DemoAndCorrectionReplay, collection_phrasings, correction_rows, encode_rows, row_bytes, row_instructions,
                                 self_imitation_rows)

__all__ = ["CorrectionConfig", "DemoAndCorrectionReplay", "correction_rows", "self_imitation_rows", "row_instructions", "collection_phrasings",
           "encode_rows", "row_bytes", "make_correction_env", "correction_env_factory", "make_correction_collector", "DAgger",
           "correction_train_config", "write_rounds_csv", "plot_rounds", "round_curves", "round_success_label", "REPLAY_MODES", "LABELS",
           "COLLECTOR_BACKENDS", "LAUNCHERS", "WORKER_SEED_STRIDE", "DISTRIBUTED_UNDER_TORCHRUN", "DISTRIBUTED_ONE_INSTRUCTION",
           "FSDP_REFUSED", "ROUND_FILE", "BUFFER_DIR", "TOKEN_DIR"]
