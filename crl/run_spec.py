"""A run's task defaults, settled once: what the task registry says, with what the user overrode.

Every script and evaluation path reads a :class:`RunSpec` instead of asking the registry itself:
the tasks trained and evaluated, whether evaluation is per task and phrasing (a suite, or a task of
several phrasings) or one task's, the re-planning interval, the control mode, robot, cameras, proprio
entries, demo source, episode limit and the default training length. The demo cache
(:class:`~crl.data.dataset.DemoDatasetSpec`) and the env (:class:`~crl.envs.ManiSkillEnv`) are built
from these values; the policy's config carries its cameras, views and proprio entries, so evaluating a
checkpoint reads them from the checkpoint, not from the registry.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

from crl.envs.tasks import get_suite, get_task, is_suite

__all__ = ["RunSpec", "replan_interval_of"]

#: env.* keys that override a task's registered setting (TaskSpec fields); the others are the run's own
TASK_OVERRIDES = ("control_mode", "cameras", "robot_uids", "camera_views", "proprio", "max_episode_steps")


def replan_interval_of(tasks: Sequence[str], value: int | None = None, chunk_size: int | None = None, *,
                       key: str = "replan_interval") -> int | None:
    """``value`` where given (checked against ``chunk_size``; ``key``: the setting it came from, for the
    error); else the tasks' ``TaskSpec.replan_interval`` where they all share one shorter than ``chunk_size``
    (a policy of shorter chunks than the recipe's runs them whole), or ``None`` (whole chunks)."""
    if value is not None:
        if chunk_size is not None and not 1 <= value <= chunk_size:
            raise ValueError(f"{key}={value} must be in [1, model.chunk_size={chunk_size}] (steps of each chunk "
                             "executed before re-planning), or null (the task's)")
        return value
    found = {get_task(name).replan_interval for name in tasks}
    interval = found.pop() if len(found) == 1 else None
    return None if interval is not None and chunk_size is not None and interval >= chunk_size else interval


@dataclass(frozen=True)
class RunSpec:
    """What a run on ``name`` (a task or a suite) uses where the user left a setting unset.

    Attributes:
        name: ``env.id``; ``tasks``: the tasks it trains and evaluates (a suite's, or some of them);
            ``env_id``: the first task's ManiSkill id.
        per_phrasing: evaluation runs per task and phrasing (:func:`~crl.evaluation.evaluate_suite`): a
            suite, or a task trained under several phrasings; else one task's (:func:`~crl.evaluation.evaluate`).
        replan_interval: steps of each chunk executed before re-planning (``None``: the whole chunk).
        control_mode, robot_uids, cameras, camera_views, proprio, max_episode_steps: the first task's
            settings with the overrides (every task of a suite must render and act alike).
        demo_source: the first task's ``TaskSpec.demo_source``, or ``data.source`` where given.
        train_steps: ``train.steps`` where given, else the longest of the tasks' ``TaskSpec.train_steps``.

    Example:
        >>> run = RunSpec.resolve("TwoRobotStackCube", chunk_size=8)
        >>> run.replan_interval, run.per_phrasing
        (4, False)
    """

    name: str
    tasks: tuple[str, ...]
    env_id: str
    per_phrasing: bool
    replan_interval: int | None
    control_mode: str
    robot_uids: str | tuple[str, ...]
    cameras: tuple[str, ...]
    camera_views: Mapping = field(default_factory=dict)
    proprio: tuple[str, ...] | None = None
    max_episode_steps: int = 100
    demo_source: str = "planner"
    train_steps: int = 6000

    @property
    def suite(self) -> bool:
        return is_suite(self.name)

    @classmethod
    def resolve(cls, name: str, *, tasks: Sequence[str] | None = None, env: Mapping | None = None, replan_interval: int | None = None,
                chunk_size: int | None = None, demo_source: str | None = None, train_steps: int | None = None,
                replan_key: str = "replan_interval") -> RunSpec:
        """The spec of a run on ``name``: ``env`` holds the user's ``env.*`` (``None`` values keep the
        task's), the other arguments the user's ``train.replan_interval``, ``model.chunk_size``,
        ``data.source`` and ``train.steps`` (``None``: the task's); ``replan_key`` names the re-plan setting in errors."""
        names = get_suite(name, tasks)  # an unknown name, or tasks of no suite, fails here naming the known ones
        given = {k: v for k, v in (env or {}).items() if k in TASK_OVERRIDES and v is not None}
        first = get_task(names[0]).with_overrides(**given)
        return cls(
            name=name, tasks=names, env_id=first.env_id, per_phrasing=is_suite(name) or len(first.instructions) > 1,
            replan_interval=replan_interval_of(names, replan_interval, chunk_size, key=replan_key),
            control_mode=first.control_mode, robot_uids=first.robot_uids, cameras=tuple(first.cameras),
            camera_views=dict(first.camera_views), proprio=tuple(first.proprio) if first.proprio is not None else None,
            max_episode_steps=first.max_episode_steps, demo_source=demo_source or first.demo_source,
            train_steps=train_steps if train_steps is not None else max(get_task(t).train_steps for t in names),
        )

    @classmethod
    def from_config(cls, cfg, *, chunk_size: int | None = None, replan_interval: int | None = None) -> RunSpec:
        """The spec of a composed ``configs/bc.yaml`` (or ``correct.yaml``, ``rollout_eval.yaml``):
        ``env.*``, ``train.replan_interval`` (or ``replan_interval``), ``model.chunk_size``, ``data.source``, ``train.steps``."""
        from omegaconf import OmegaConf

        env = OmegaConf.to_container(cfg.env, resolve=True)
        train = cfg.get("train") or {}
        data = cfg.get("data") or {}
        model = cfg.get("model") or {}
        given, key = (replan_interval, "replan_interval") if replan_interval is not None else \
            (train.get("replan_interval"), "train.replan_interval")
        return cls.resolve(cfg.env.id, tasks=env.get("tasks"), env=env, replan_interval=given, replan_key=key,
                           chunk_size=chunk_size if chunk_size is not None else model.get("chunk_size"),
                           demo_source=data.get("source"), train_steps=train.get("steps"))
