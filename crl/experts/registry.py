"""Which expert solves which task."""

from __future__ import annotations

from typing import Callable

from crl.experts.bimanual import TwoRobotPickCubeExpert, TwoRobotStackCubeExpert
from crl.experts.panda import PickCubeExpert, PushCubeExpert, StackCubeExpert
from crl.experts.peg import PegInsertionSideExpert

__all__ = ["EXPERTS", "make_expert", "has_expert", "check_expert"]

#: ManiSkill task id -> expert class; an expert maps a ManiSkill env to its next flat action
EXPERTS: dict[str, Callable[..., Callable]] = {
    env_id: cls
    for cls in (PickCubeExpert, StackCubeExpert, PushCubeExpert, PegInsertionSideExpert, TwoRobotPickCubeExpert,
                TwoRobotStackCubeExpert)
    for env_id in cls.env_ids
}


def has_expert(env_id: str) -> bool:
    return env_id in EXPERTS


def make_expert(env_id: str, **kwargs) -> Callable:
    """The scripted expert for ManiSkill task ``env_id`` (e.g. ``"PickCube-v1"``).

    Example:
        >>> make_expert("PickCube-v1", gain=0.5)
    """
    if env_id not in EXPERTS:
        raise ValueError(f"no scripted expert for {env_id}; experts exist for {sorted(EXPERTS)}")
    return EXPERTS[env_id](**kwargs)


def check_expert(env_id: str, control_mode: str | None = None, what: str = "data.source=expert") -> None:
    """Raise, naming what is missing, unless an expert solves ``env_id`` (acting in ``control_mode``,
    where given)."""
    if env_id not in EXPERTS:
        raise ValueError(f"{what}: no scripted expert for {env_id}; experts exist for {sorted(EXPERTS)}")
    expert = EXPERTS[env_id]
    if control_mode is not None and expert.control_mode != control_mode:
        raise ValueError(f"{what}: the {env_id} expert acts in {expert.control_mode}, not control_mode={control_mode}")
