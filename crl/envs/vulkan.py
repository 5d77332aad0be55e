"""Point SAPIEN at the project's software Vulkan driver, when one was installed.

``scripts/setup_vulkan.py`` (run by ``make``) unpacks Mesa lavapipe and the Vulkan loader into
``.vulkan/`` on machines with no usable Vulkan driver. This module makes them visible to the
current process before SAPIEN creates its renderer, so users never export anything:

- ``VK_ICD_FILENAMES`` names the lavapipe ICD json;
- the unpacked shared libraries (``libvulkan.so.1``, a newer ``libdrm``) are loaded by absolute
  path. The dynamic loader reads ``LD_LIBRARY_PATH`` only at process start, but a library already
  loaded satisfies later lookups of its soname, so preloading is enough.

Where ``.vulkan/`` does not exist (a machine with a GPU, or a system-wide Mesa >= 25) nothing changes.
"""

from __future__ import annotations

import ctypes
import os
from pathlib import Path

_DEFAULT_DIR = Path(__file__).resolve().parents[2] / ".vulkan"
_configured = False


def vulkan_dir() -> Path:
    """Where the software driver lives: ``$CRL_VULKAN_DIR`` or ``<repo>/.vulkan``."""
    return Path(os.environ.get("CRL_VULKAN_DIR", _DEFAULT_DIR))


def configure_vulkan() -> str | None:
    """Make the project's lavapipe the Vulkan driver of this process, if installed.

    Idempotent; call before the first ``gym.make`` of a ManiSkill env. Respects a
    ``VK_ICD_FILENAMES`` the user set. Returns the ICD json in use, or None for the system's.

    Example:
        >>> from crl.envs.vulkan import configure_vulkan
        >>> icd = configure_vulkan()  # then gym.make("PickCube-v1", ...)
    """
    global _configured
    root = vulkan_dir()
    icd = root / "lvp_icd.json"
    if _configured or not icd.exists():
        return os.environ.get("VK_ICD_FILENAMES")
    os.environ.setdefault("VK_ICD_FILENAMES", str(icd))
    libs = sorted((root / "root").glob("usr/lib/*-linux-gnu"))
    # order matters: libdrm before the loader, the loader before anything that dlopens it
    # SAPIEN looks for libvulkan.so.1 on LD_LIBRARY_PATH (else falls back to a bundled loader,
    # with a warning); spawned worker processes read it at start-up.
    os.environ["LD_LIBRARY_PATH"] = os.pathsep.join(
        [*map(str, libs), *filter(None, os.environ.get("LD_LIBRARY_PATH", "").split(os.pathsep))]
    )
    for pattern in ("libdrm.so.2", "libdrm_amdgpu.so.1", "libvulkan.so.1"):
        for lib_dir in libs:
            path = lib_dir / pattern
            if path.exists():
                ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    _configured = True
    return os.environ["VK_ICD_FILENAMES"]
