"""One connection's episode: crl's own closed-loop actor, fed one observation per request.

``env.rollout`` hands the actor a tensordict per step that carries, beside the new observation, what
the actor wrote at the previous step (the chunk being executed and how far into it:
``MultiStepActorWrapper``'s cache and counter), and ``is_init`` from TorchRL's ``InitTracker`` at a
reset. :class:`ClosedLoopSession` does the same between requests, so the actions a client receives
are the ones :func:`crl.modules.make_closed_loop_actor` would take in the process, bit for bit.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.modules import MultiStepActorWrapper

from crl import keys
from crl.modules.policy import CompressorVLAPolicy

__all__ = ["ClosedLoopSession", "INIT_KEY"]

#: TorchRL's InitTracker flag: True at the first step of an episode
INIT_KEY = "is_init"


class ClosedLoopSession:
    """The step-by-step state of one client: the actor's cache of the current chunk, nothing else.

    Args:
        actor: the policy's closed-loop actor (:func:`crl.modules.make_closed_loop_actor`), shared
            by every session: it keeps its state in the tensordicts, not in itself.

    Example:
        >>> session = ClosedLoopSession(make_closed_loop_actor(policy, replan_interval=4))
        >>> action, replanned = session.act(observation, reset=True)   # (A,), True: a new chunk
        >>> action, replanned = session.act(next_observation)          # the chunk's second action, False
    """

    def __init__(self, actor: MultiStepActorWrapper):
        self.actor = actor
        self._carried: TensorDict | None = None  # what the actor wrote at the last step, but the action

    @property
    def policy(self) -> CompressorVLAPolicy:
        return self.actor.actor

    def act(self, observation: TensorDict, *, reset: bool = False) -> tuple[torch.Tensor, bool]:
        """The next action (A,) for ``observation`` (batch size ``[]``, crl's env layout), and whether the
        policy ran for it (a new chunk: at a reset, the first request, or every ``replan_interval`` steps)."""
        start = reset or self._carried is None
        td = observation.copy()
        td.set(INIT_KEY, torch.tensor([start]))
        if not start:
            td.update(self._carried)  # as env.rollout carries the actor's entries (step_mdp keeps them)
        with torch.no_grad():
            td = self.actor(td)
        self._carried = td.exclude(keys.OBSERVATION_KEY, keys.INSTRUCTION_KEY, INIT_KEY, keys.ACTION_KEY)
        replanned = bool(td.get(self.actor.counter_key).item() == 1)  # the counter restarts at each new chunk
        return td.get(keys.ACTION_KEY), replanned

    def chunk(self, observation: TensorDict) -> torch.Tensor:
        """A fresh chunk (chunk, A) in env units for ``observation``: the policy alone. The step-by-step
        state is neither read nor changed."""
        with torch.no_grad():
            return self.policy(observation.copy()).get(keys.ACTION_CHUNK_KEY)
