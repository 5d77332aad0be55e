"""Writing files and directories so that a reader never sees half of one."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

__all__ = ["write_text_atomic", "replace_directory"]


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to a temporary file beside ``path``, then rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def replace_directory(staging: str | os.PathLike, final: str | os.PathLike) -> Path:
    """Move a complete ``staging`` directory to ``final``, replacing an older one only once the
    new one is complete (two renames; the old copy is deleted last)."""
    staging, final = Path(staging), Path(final)
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        os.replace(final, old)
        os.replace(staging, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(staging, final)
    return final
