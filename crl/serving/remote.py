"""A served policy as a TorchRL actor, and :func:`crl.evaluation.evaluate`'s episodes run through it.

The env is built from the server's metadata as :func:`crl.evaluation.evaluate` builds it from the
policy (image size, cameras, and the camera views and proprio entries the checkpoint carries), the
actor sends ``reset`` where TorchRL's ``InitTracker`` flags a new episode, and the server re-plans
as the in-process closed-loop actor does: the same seeds give the same episodes, action for action.
"""

from __future__ import annotations

import math
import statistics
import time
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tqdm import tqdm

from crl import keys
from crl.envs import make_env
from crl.evaluation import EVAL_SEED_BASE, Outcomes
from crl.modules.policy import with_init_tracker
from crl.serving.client import Client
from crl.serving.session import INIT_KEY

__all__ = ["RemoteActor", "remote_env_kwargs", "remote_evaluate", "latency_ms"]


def latency_ms(seconds: Sequence[float]) -> dict:
    """``{"median", "p99", "mean"}`` in milliseconds and ``requests``, of per-request times in seconds
    (p99: the value 99% of requests stay at or under, nearest rank).

    Example:
        >>> latency_ms([0.001, 0.002, 0.003])
        {'median': 2.0, 'p99': 3.0, 'mean': 2.0, 'requests': 3}
    """
    if not seconds:
        return {"median": None, "p99": None, "mean": None, "requests": 0}
    ordered = sorted(seconds)
    p99 = ordered[max(0, math.ceil(0.99 * len(ordered)) - 1)]
    return {"median": 1e3 * statistics.median(ordered), "p99": 1e3 * p99, "mean": 1e3 * statistics.fmean(ordered),
            "requests": len(ordered)}


class RemoteActor(TensorDictModuleBase):
    """Reads an observation of one crl env (batch size ``[]``), asks the server, writes ``action``.

    Example:
        >>> env = with_init_tracker(make_env("PickCube", image_size=64))
        >>> env.rollout(20, RemoteActor(Client("127.0.0.1", 8765)))
    """

    def __init__(self, client: Client):
        super().__init__()
        self.client = client
        meta = client.metadata
        self.cameras = list(meta["images"]["cameras"])
        self.in_keys = [(*keys.IMAGE_KEY, c) for c in self.cameras] + [keys.STATE_KEY] * bool(meta["state"]["size"]) + \
            [keys.INSTRUCTION_KEY, INIT_KEY]
        self.out_keys = [keys.ACTION_KEY]
        #: seconds per request, round trip (the policy's time on the server included)
        self.latencies: list[float] = []

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims:
            raise ValueError(f"RemoteActor drives one env (batch size []); got batch size {tuple(tensordict.batch_size)}")
        images = {c: tensordict.get((*keys.IMAGE_KEY, c)).numpy() for c in self.cameras}
        state = tensordict.get(keys.STATE_KEY).numpy() if keys.STATE_KEY in self.in_keys else None
        start = time.perf_counter()
        action = self.client.act(images, state, tensordict[keys.INSTRUCTION_KEY], reset=bool(tensordict.get(INIT_KEY).any()))
        self.latencies.append(time.perf_counter() - start)
        return tensordict.set(keys.ACTION_KEY, torch.tensor(action))


def remote_env_kwargs(metadata: dict, env_kwargs: dict | None = None) -> dict:
    """``make_env`` arguments for the served policy: what :func:`crl.evaluation.policy_env_kwargs` gives for
    it in the process (its image size and cameras, and the camera views and proprio entries it carries,
    ``None`` keeping the task's), ``env_kwargs`` overriding."""
    images, policy = metadata["images"], metadata["policy"]
    if images["height"] != images["width"]:
        raise ValueError(f"the server's policy reads {images['height']}x{images['width']} images; crl's envs render square ones")
    carried = {"camera_views": policy["camera_views"], "proprio": policy["proprio"]}
    return {"image_size": images["height"], "cameras": list(images["cameras"]),
            **{k: v for k, v in carried.items() if v is not None}, **(env_kwargs or {})}


def remote_evaluate(client: Client, task: str, *, episodes: int, seed: int = EVAL_SEED_BASE, stop_on_success: bool = False,
                    env_kwargs: dict | None = None, exclude_seeds: Sequence[int] = (), progress: bool = True) -> dict:
    """:func:`crl.evaluation.evaluate`'s episodes (seeds ``seed, seed+1, ...``) with the policy behind ``client``.

    Returns:
        what :func:`~crl.evaluation.evaluate` returns but recordings and ``policy_latency_ms`` (``success_rate``:
        success once, ``success_at_end``, ``success_per_episode``, ``subgoal_rates``, ``seeds``, ...), plus
        ``request_latency_ms``: the round trip of one request (:func:`latency_ms`).

    Example:
        >>> with Client("127.0.0.1", 8765) as client:
        ...     remote_evaluate(client, "PickCube", episodes=10, seed=1_000_000)["success_rate"]
    """
    seeds = list(range(seed, seed + episodes))
    overlap = sorted(set(seeds) & set(exclude_seeds))
    if overlap:
        raise ValueError(f"evaluation seeds {overlap[:5]}... are demo seeds: evaluate on seeds the demos did not use")
    env = with_init_tracker(make_env(task, ignore_terminations=not stop_on_success, **remote_env_kwargs(client.metadata, env_kwargs)))
    try:
        served = client.metadata["action"]["dim"]
        if env.action_spec.shape[-1] != served:
            raise ValueError(f"the server's policy predicts {served}-D actions; env {task} takes {env.action_spec.shape[-1]}-D actions")
        actor = RemoteActor(client)
        outcomes = Outcomes()
        for s in tqdm(seeds, desc=f"evaluating on {task} through the server", disable=not progress, leave=False):
            env.set_seed(s)  # as evaluate: one seeded reset per episode, the episode ending at done
            with torch.no_grad():
                outcomes.add(env.rollout(env.base_env.task.max_episode_steps, actor, break_when_any_done=True), env)
    finally:
        env.close()
    return {**outcomes.summary(seeds), "request_latency_ms": latency_ms(actor.latencies)}
