"""Closed-loop evaluation of a policy in a crl env, on chosen seeds.

ManiSkill's protocol for policies learnt from demos: run each episode for the task's full limit
(``ignore_terminations``), report ``success_once`` (success at any step) and ``success_at_end``.
``stop_on_success=True`` ends an episode at its first success instead: the same success rate
(``success_once``) for less simulation, for the evaluations made during training.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import torch
from tqdm import tqdm

from crl import keys
from crl.envs import make_env
from crl.envs.tasks import SUITES, get_suite, get_task
from crl.io import spawn_pool
from crl.modules.policy import CompressorVLAPolicy, make_closed_loop_actor, with_init_tracker

__all__ = ["evaluate", "evaluate_suite", "validation", "with_task_success", "EpisodeRecording", "Outcomes", "policy_env_kwargs", "subgoal_rates", "format_rates", "EVAL_SEED_BASE",
           "VALIDATION_SEED_BASE"]

#: the final (test) evaluation's seeds start here; demos use seeds from 0 up
EVAL_SEED_BASE = 1_000_000
#: in-training and per-round evaluations (``train.eval_seed``) start here: a validation block, so that the
#: curves a run is watched by and the figure it reports never share an episode
VALIDATION_SEED_BASE = 2_000_000


def policy_env_kwargs(policy: CompressorVLAPolicy, env_kwargs: dict | None = None) -> dict:
    """``make_env`` arguments for evaluating ``policy``: the camera views and proprio entries it was
    trained on (``policy.config.camera_views`` / ``.proprio``) unless ``env_kwargs`` names others,
    plus ``env_kwargs``."""
    trained = {"camera_views": policy.config.camera_views, "proprio": policy.config.proprio}
    return {**{k: v for k, v in trained.items() if v is not None}, **(env_kwargs or {})}


@dataclass
class EpisodeRecording:
    """One recorded evaluation episode, frame by frame (frame 0 is the reset).

    Attributes:
        seed: the episode's seed.
        cameras: the policy's own view, ``{camera: uint8 (T+1, 3, H, W)}``.
        human: the human-view camera (:meth:`ManiSkillEnv.render_human_view`), uint8
            ``(T+1, H', W', 3)``, or ``None`` where it was not rendered.
        flags: for each frame, the subgoals (ManiSkill's boolean ``info`` entries) reached by then.
        instruction: the instruction the policy was given.
    """

    seed: int
    cameras: dict[str, torch.Tensor]
    human: torch.Tensor | None = None
    flags: list[dict[str, bool]] = field(default_factory=list)
    instruction: str = ""  # the phrasing the policy was given

    def __len__(self) -> int:
        return next(iter(self.cameras.values())).shape[0]


#: which success a results file reports, written beside the figures (references differ on it)
SUCCESS_REPORTED = ("success_rate: once per episode, at any step (ManiSkill's success_once); success_at_end: at the "
                    "episode's last step, measured only when episodes run to their limit (full_episodes=true)")


def evaluate(
    policy: CompressorVLAPolicy,
    task: str,
    *,
    episodes: int,
    seed: int = EVAL_SEED_BASE,
    replan_interval: int | None = None,
    stop_on_success: bool = False,
    exclude_seeds: Sequence[int] = (),
    env=None,
    env_kwargs: dict | None = None,
    progress: bool = True,
    record: int = 0,
    human_view: bool = True,
    num_envs: int = 1,
) -> dict:
    """Run ``episodes`` episodes on seeds ``seed, seed+1, ...`` and report success.

    Args:
        policy: the policy (its encoder's image size decides the env's).
        task: a crl task name.
        replan_interval: steps of each chunk executed before re-planning (None: the whole chunk).
        exclude_seeds: seeds that must not be evaluated on (the demos'): overlapping is an error.
        env: an env to reuse (built with ``ignore_terminations=not stop_on_success``); else one is made.
        record: keep the frames of the first ``record`` episodes (``recordings`` in the result: one
            :class:`EpisodeRecording` per episode).
        human_view: in recorded episodes, also render the human-view camera at every step (the
            other episodes never render it, so evaluation speed is unchanged).
        num_envs: simulator processes (spawned; one simulator each). Each takes a contiguous block
            of the seeds, so the results equal a single-process run's.

    Returns:
        ``success_rate`` (success once), ``success_at_end``, ``episodes``, ``mean_episode_length``,
        ``policy_latency_ms`` (per chunk), ``seeds``, ``subgoal_rates`` (see :func:`subgoal_rates`).
    """
    seeds = list(range(seed, seed + episodes))
    env_kwargs = policy_env_kwargs(policy, env_kwargs)  # render what the policy was trained on
    overlap = sorted(set(seeds) & set(exclude_seeds))
    if overlap:
        raise ValueError(f"evaluation seeds {overlap[:5]}... are demo seeds: evaluate on seeds the demos did not use")
    if num_envs < 1:
        raise ValueError(f"num_envs={num_envs} must be >= 1")
    if env is not None and num_envs > 1:
        raise ValueError(f"evaluate got an env and num_envs={num_envs}: the env lives in this process and cannot be "
                         "split over simulator processes; pass one or the other")
    if num_envs > 1 and episodes > 1:
        return _evaluate_in_processes(policy, task, seeds, num_envs, record=record, human_view=human_view,
                                      replan_interval=replan_interval,
                                      stop_on_success=stop_on_success, env_kwargs=env_kwargs)
    own_env = env is None
    if own_env:
        size = policy.config.vision.image_size
        env = make_env(task, image_size=size, cameras=policy.config.cameras, ignore_terminations=not stop_on_success, **env_kwargs)
    if "is_init" not in env.observation_spec.keys():  # chunked actors need InitTracker's flag
        env = with_init_tracker(env)
    actor = make_closed_loop_actor(policy, replan_interval)
    latencies: list[float] = []
    timer = policy.register_forward_pre_hook(lambda *a: latencies.append(-time.perf_counter()))
    timer_end = policy.register_forward_hook(lambda *a: latencies.__setitem__(-1, latencies[-1] + time.perf_counter()))
    outcomes, recorded = Outcomes(), []
    was_training = policy.training
    policy.eval()
    try:
        for s in tqdm(seeds, desc=f"evaluating on {task}", disable=not progress, leave=False):
            env.set_seed(s)
            with torch.no_grad():
                if len(recorded) < record:
                    td, episode = _recorded_rollout(env, actor, s, policy.config.cameras, human_view)
                    recorded.append(episode)
                else:
                    td = env.rollout(env.base_env.task.max_episode_steps, actor, break_when_any_done=True)
            outcomes.add(td, env)
    finally:
        timer.remove()
        timer_end.remove()
        policy.train(was_training)
        if own_env:
            env.close()
    return {**outcomes.summary(seeds), "policy_latency_ms": 1e3 * sum(latencies) / max(len(latencies), 1), "recordings": recorded}


def _recorded_rollout(env, actor, seed: int, cameras, human_view: bool):
    """One episode as ``env.rollout`` runs it, keeping every frame (and the human view)."""
    base = env.base_env
    views, flags = [], []

    def watch(*_) -> None:  # after the reset and after every step
        flags.append(dict(base.episode_flags))
        if human_view:
            views.append(base.render_human_view())

    first = env.reset()
    watch()
    td = env.rollout(base.task.max_episode_steps, actor, break_when_any_done=True, auto_reset=False,
                     tensordict=first, callback=watch)
    if len(flags) == td.shape[-1]:  # rollout calls back after every step but the last (it stops first)
        watch()
    if len(flags) != td.shape[-1] + 1:
        raise RuntimeError(f"recorded {len(flags)} frames of a {td.shape[-1]}-step episode: expected one per step and the reset")
    frames = {c: torch.cat([td[(*keys.IMAGE_KEY, c)][:1], td[("next", *keys.IMAGE_KEY, c)]]) for c in cameras}
    return td, EpisodeRecording(seed, frames, torch.stack(views) if views else None, flags, instruction=base.instruction)


class Outcomes:
    """What every evaluation loop keeps of its episodes (one ``env.rollout`` each) and reports from them.

    Example:
        >>> outcomes = Outcomes()
        >>> outcomes.add(env.rollout(100, actor, break_when_any_done=True), env)
        >>> outcomes.summary(seeds)["success_rate"]
    """

    def __init__(self):
        self.success_once: list[bool] = []
        self.success_end: list[bool] = []
        self.lengths: list[int] = []
        self.flags: list[dict[str, bool]] = []

    def add(self, td, env) -> None:
        """One episode's rollout ``td`` (``[T]``) on ``env`` (its base env's ``episode_flags``, where it has them)."""
        success = td["next", keys.SUCCESS_KEY].reshape(-1)
        self.success_once.append(bool(success.any()))
        self.success_end.append(bool(success[-1]))
        self.lengths.append(int(td.shape[-1]))
        self.flags.append(dict(getattr(env.base_env, "episode_flags", {})))

    def summary(self, seeds: Sequence[int]) -> dict:
        """``success_rate`` (success once per episode), ``success_at_end``, ``episodes``, ``mean_episode_length``,
        ``seeds``, ``success_per_episode``, ``subgoal_rates`` (:func:`subgoal_rates`), ``flags_per_episode``."""
        n = max(len(self.lengths), 1)
        return {"success_rate": sum(self.success_once) / n, "success_at_end": sum(self.success_end) / n, "episodes": len(self.lengths),
                "mean_episode_length": sum(self.lengths) / n, "seeds": list(seeds), "success_per_episode": self.success_once,
                "subgoal_rates": subgoal_rates(self.flags), "flags_per_episode": self.flags}


def subgoal_rates(flags_per_episode: Sequence[dict[str, bool]]) -> dict[str, float]:
    """The fraction of episodes in which each of ManiSkill's boolean ``info`` entries was True at
    some step (e.g. ``{"is_grasped": 0.9, "is_obj_placed": 0.7, "success": 0.6}`` for PickCube):
    how far a failing policy gets."""
    names = sorted({name for flags in flags_per_episode for name in flags})
    n = max(len(flags_per_episode), 1)
    return {name: sum(flags.get(name, False) for flags in flags_per_episode) / n for name in names}


def format_rates(rates: dict[str, float]) -> str:
    """``{"is_grasped": 0.9, "success": 0.6}`` -> ``"is_grasped 90%, success 60%"``."""
    return ", ".join(f"{name} {rate:.0%}" for name, rate in rates.items())


def _worker(job: dict) -> dict:
    import warnings

    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    policy = CompressorVLAPolicy.from_pretrained(job.pop("checkpoint"))
    return evaluate(policy, progress=False, **job)


def _evaluate_in_processes(policy, task, seeds, num_envs, *, record, **kwargs) -> dict:
    import tempfile

    num_envs = min(num_envs, len(seeds))
    bounds = [round(i * len(seeds) / num_envs) for i in range(num_envs + 1)]
    blocks = [seeds[a:b] for a, b in zip(bounds, bounds[1:])]
    with tempfile.TemporaryDirectory(prefix="crl-eval-") as tmp:
        checkpoint = policy.save_pretrained(f"{tmp}/policy")
        # the first `record` episodes, wherever their block runs
        jobs = [dict(checkpoint=str(checkpoint), task=task, episodes=len(b), seed=b[0],
                     record=max(0, min(len(b), record - bounds[i])), **kwargs) for i, b in enumerate(blocks)]
        with spawn_pool(num_envs) as pool:
            parts = list(tqdm(pool.imap(_worker, jobs), total=len(jobs), desc=f"evaluating on {task} in {num_envs} processes"))
    n = len(seeds)
    per_episode = [s for part in parts for s in part["success_per_episode"]]
    flags = [f for part in parts for f in part["flags_per_episode"]]
    return {
        "success_rate": sum(per_episode) / n,
        "success_at_end": sum(p["success_at_end"] * p["episodes"] for p in parts) / n,
        "episodes": n,
        "mean_episode_length": sum(p["mean_episode_length"] * p["episodes"] for p in parts) / n,
        "policy_latency_ms": sum(p["policy_latency_ms"] for p in parts) / len(parts),
        "seeds": [s for part in parts for s in part["seeds"]],
        "success_per_episode": per_episode,
        "subgoal_rates": subgoal_rates(flags),
        "flags_per_episode": flags,
        "recordings": [r for part in parts for r in part["recordings"]],
    }


def validation(task: str, tasks: Sequence[str] | None = None, *, replan_interval: int | None = None, exclude_seeds: Sequence[int] = (),
               env_kwargs: dict | None = None, num_envs: int = 1, split_over_tasks: bool = False):
    """The in-training (validation) evaluation of a run on ``task`` (a suite: its ``tasks``, or all):
    ``fn(policy, episodes, seed) -> result``, episodes ending at their first success. A task:
    :func:`evaluate`; a suite: :func:`evaluate_suite` with each task's success as its subgoals
    (:func:`with_task_success`), ``episodes`` per task, or with ``split_over_tasks`` at least ``episodes``
    over them all, the same number per task (20 over 6 tasks: 4 each).

    Example:
        >>> fn = validation("PickCube", replan_interval=None, exclude_seeds=dataset.seeds)
        >>> fn(policy, 10, VALIDATION_SEED_BASE)["success_rate"]
    """
    common = dict(replan_interval=replan_interval, stop_on_success=True, exclude_seeds=exclude_seeds, env_kwargs=env_kwargs,
                  num_envs=num_envs)
    names = get_suite(task, tasks) if task in SUITES else (task,)

    def run(policy: CompressorVLAPolicy, episodes: int, seed: int) -> dict:
        if task in SUITES:
            per_task = -(-episodes // len(names)) if split_over_tasks else episodes
            return with_task_success(evaluate_suite(policy, names, episodes=per_task, seed=seed, **common))
        return evaluate(policy, task, episodes=episodes, seed=seed, **common)

    return run


def with_task_success(result: dict) -> dict:
    """An :func:`evaluate_suite` result whose ``subgoal_rates`` are each task's success
    (``<task>_success``): what training curves and round records plot for a suite."""
    return {**result, "subgoal_rates": {f"{name}_success": t["success_rate"] for name, t in result["tasks"].items()}}


def evaluate_suite(
    policy: CompressorVLAPolicy,
    name: str | Sequence[str],
    *,
    episodes: int,
    instructions: str = "train",
    seed: int = EVAL_SEED_BASE,
    env_kwargs: dict | None = None,
    num_envs: int = 1,
    **kwargs,
) -> dict:
    """Success on every task of suite ``name`` (a task name: that task alone; a list: those tasks),
    ``episodes`` per task.

    Each task's episodes are split over its phrasings of the set ``instructions`` (``"train"``: the
    phrasings trained on; ``"heldout"``: paraphrases never trained on, :attr:`TaskSpec.heldout_instructions`)
    in contiguous blocks of seeds from ``seed``, the env giving the policy that phrasing. With
    ``num_envs > 1`` every (task, phrasing) block runs in one pool of spawned simulator processes.
    Other keyword arguments go to :func:`evaluate` (``stop_on_success``, ``exclude_seeds``, ...);
    ``record=N`` records the first N episodes over all blocks.

    Returns:
        what :func:`evaluate` returns, each rate the mean over the tasks (``subgoal_rates``: one task's
        subgoals, or a suite's success per task), plus ``instructions`` and ``tasks``: per task
        ``success_rate``, ``success_at_end``, ``episodes``, ``mean_episode_length``, ``subgoal_rates``
        and ``phrasings`` (success per phrasing). ``recordings`` carry the phrasing each episode had.
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes} must be >= 1 per task")
    if num_envs < 1:
        raise ValueError(f"num_envs={num_envs} must be >= 1")
    tasks = get_suite(name) if isinstance(name, str) else tuple(name)
    name = name if isinstance(name, str) else "+".join(tasks)
    env_kwargs = policy_env_kwargs(policy, env_kwargs)
    blocks = []  # (task, phrasing, first seed, episodes)
    for task in tasks:
        phrasings = get_task(task).phrasings(instructions)
        bounds = [round(i * episodes / len(phrasings)) for i in range(len(phrasings) + 1)]
        blocks += [(task, text, seed + a, b - a) for text, a, b in zip(phrasings, bounds, bounds[1:]) if b > a]
    to_record, jobs = kwargs.pop("record", 0), []
    for task, text, first, n in blocks:  # the first ``record`` episodes are recorded, wherever their block runs
        jobs.append(dict(task=task, episodes=n, seed=first, env_kwargs={**env_kwargs, "instruction": text},
                         record=min(n, to_record), **kwargs))
        to_record -= jobs[-1]["record"]
    if num_envs == 1 or len(jobs) == 1:
        parts = [evaluate(policy, progress=False, **job) for job in tqdm(jobs, desc=f"evaluating on {name}")]
    else:
        import tempfile

        with tempfile.TemporaryDirectory(prefix="crl-eval-") as tmp:
            checkpoint = str(policy.save_pretrained(f"{tmp}/policy"))
            with spawn_pool(min(num_envs, len(jobs))) as pool:
                parts = list(tqdm(pool.imap(_worker, [dict(checkpoint=checkpoint, **job) for job in jobs]), total=len(jobs),
                                  desc=f"evaluating on {name} in {min(num_envs, len(jobs))} processes"))
    summary = {}
    for task in tasks:
        mine = [(text, part) for (block_task, text, _, _), part in zip(blocks, parts) if block_task == task]
        n = sum(part["episodes"] for _, part in mine)
        weighted = lambda key: sum(part[key] * part["episodes"] for _, part in mine) / n  # noqa: E731
        summary[task] = {
            "success_rate": weighted("success_rate"), "success_at_end": weighted("success_at_end"), "episodes": n,
            "mean_episode_length": weighted("mean_episode_length"),
            "subgoal_rates": subgoal_rates([f for _, part in mine for f in part["flags_per_episode"]]),
            "phrasings": {text: part["success_rate"] for text, part in mine},
        }
    mean = lambda key: sum(t[key] for t in summary.values()) / len(summary)  # noqa: E731
    return {
        "success_rate": mean("success_rate"),
        "success_at_end": mean("success_at_end"),
        "mean_episode_length": mean("mean_episode_length"),
        "episodes": sum(t["episodes"] for t in summary.values()),
        "instructions": instructions,
        "tasks": summary,
        "seeds": [s for part in parts for s in part["seeds"]],
        "success_per_episode": [s for part in parts for s in part["success_per_episode"]],
        # one task: its subgoals; a suite: each task's success
        "subgoal_rates": summary[tasks[0]]["subgoal_rates"] if len(tasks) == 1 else
        {f"{task}_success": t["success_rate"] for task, t in summary.items()},
        "policy_latency_ms": sum(p["policy_latency_ms"] for p in parts) / len(parts),
        "recordings": [r for part in parts for r in part["recordings"]],
    }
