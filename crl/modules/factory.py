"""Build a Compressor-VLA policy from Hydra config groups, sized to an env.

    >>> from crl.envs import make_env
    >>> from crl.modules.factory import load_config_group, policy_from_config
    >>> env = make_env("PickCube", image_size=64)
    >>> policy = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), env=env)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from crl import keys
from crl.modules.config import PolicyConfig
from crl.modules.policy import CompressorVLAPolicy

__all__ = ["CONFIG_DIR", "load_config_group", "policy_config", "env_sizes", "policy_from_config"]

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"


def _plain(cfg: Any) -> dict:
    from omegaconf import DictConfig, OmegaConf

    if cfg is None:
        return {}
    return OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)


def load_config_group(group: str, name: str) -> dict:
    """``configs/<group>/<name>.yaml`` as a dict (what Hydra would put at ``cfg.<group>``)."""
    from omegaconf import OmegaConf

    path = CONFIG_DIR / group / f"{name}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml"))
        raise ValueError(f"unknown {group} config {name!r}; known: {known}")
    return OmegaConf.to_container(OmegaConf.load(path), resolve=True)


def env_sizes(env) -> dict[str, Any]:
    """``action_dim``, ``proprio_dim``, ``cameras``, ``image_size`` (and camera views and proprio
    entries) read off a crl env."""
    spec = env.observation_spec
    sizes: dict[str, Any] = {"action_dim": int(env.action_spec.shape[-1])}
    sizes["proprio_dim"] = int(spec[keys.STATE_KEY].shape[-1]) if keys.STATE_KEY in spec.keys(True) else 0
    if keys.IMAGE_KEY in spec.keys(True):
        images = spec[keys.IMAGE_KEY]
        sizes["cameras"] = list(images.keys())
        sizes["image_size"] = tuple({tuple(images[c].shape[-2:]) for c in images.keys()})
        task = getattr(env, "task", None)  # a ManiSkillEnv (not a ParallelEnv of them) knows its views
        if task is not None:
            sizes["camera_views"] = dict(task.camera_views)
            sizes["proprio"] = list(task.proprio) if task.proprio is not None else None
    return sizes


def policy_config(model: Mapping, compressor: Mapping, **overrides) -> PolicyConfig:
    """Merge a ``model`` group, a ``compressor`` group and overrides into a validated PolicyConfig."""
    fields = {**_plain(model), "compressor": _plain(compressor), **overrides}
    return PolicyConfig.from_dict(fields)


def policy_from_config(model: Mapping, compressor: Mapping, *, env=None, return_attention: bool = False, **overrides) -> CompressorVLAPolicy:
    """A policy whose action size, proprio size and cameras match ``env`` (if given).

    The env must render at the vision tower's resolution: a mismatch is an error naming both.
    """
    if env is not None:
        sizes = env_sizes(env)
        image_sizes = sizes.pop("image_size", ())
        vision_size = _plain(model).get("vision", {}).get("image_size")
        if vision_size is not None and image_sizes and image_sizes != ((vision_size, vision_size),):
            raise ValueError(
                f"the env renders {list(image_sizes)} images; the model's vision.image_size={vision_size}: "
                f"set env.image_size={vision_size}"
            )
        overrides = {**sizes, **overrides}
    return CompressorVLAPolicy(policy_config(model, compressor, **overrides), return_attention=return_attention)
