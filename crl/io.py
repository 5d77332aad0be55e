"""Writing files and directories so that a reader never sees half of one."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["write_text_atomic", "save_figure", "replace_directory", "staged_directory", "recover_directory", "with_extension"]


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to a temporary file beside ``path``, then rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def save_figure(fig, path: str | os.PathLike, dpi: int = 100) -> Path:
    """Save a matplotlib figure as a PNG beside ``path``, rename it over ``path``, and close the figure."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=dpi)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def with_extension(stem: str | os.PathLike, extension: str) -> Path:
    """``stem`` + ``extension`` (e.g. ``".json"``), keeping every dot of ``stem``: a results stem such
    as ``correction-PickCube-share0.1`` is not a file name with suffix ``.1``, as ``Path.with_suffix``
    would take it. A stem that already ends in ``.json`` or ``.md`` has that extension replaced."""
    stem = Path(stem)
    if stem.suffix in (".json", ".md"):
        stem = stem.with_suffix("")
    return stem.with_name(stem.name + extension)


def _old_copies(final: Path) -> list[Path]:
    return sorted(final.parent.glob(f".{final.name}.old-*"), key=lambda p: p.stat().st_mtime)


def replace_directory(staging: str | os.PathLike, final: str | os.PathLike) -> Path:
    """Move a complete ``staging`` directory to ``final``, replacing an older one only once the
    new one is complete (two renames; the old copy is deleted last).

    A crash between the two renames leaves no ``final`` but the complete old copy beside it
    (``.<final>.old-<pid>``): :func:`recover_directory` puts it back.
    """
    staging, final = Path(staging), Path(final)
    if final.exists() and not final.is_dir():
        raise NotADirectoryError(f"{final} is a file; expected a directory there (or nothing)")
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        os.replace(final, old)
        os.replace(staging, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(staging, final)
    for leftover in _old_copies(final):  # from runs that crashed after their first rename
        shutil.rmtree(leftover, ignore_errors=True)
    return final


@contextlib.contextmanager
def staged_directory(final: str | os.PathLike) -> Iterator[Path]:
    """A fresh staging directory beside ``final`` (hidden, same file system) to write into; when the
    block ends it becomes ``final`` through :func:`replace_directory`, and if the block raises it is
    removed and ``final`` is left as it was."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
    try:
        yield staging
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    replace_directory(staging, final)


def recover_directory(final: str | os.PathLike) -> bool:
    """Undo a :func:`replace_directory` cut off between its renames: with ``final`` missing, its
    newest complete old copy becomes ``final`` again. Older copies are deleted. True if recovered."""
    final = Path(final)
    old = _old_copies(final)
    recovered = False
    if old and not final.exists():
        os.replace(old.pop(), final)
        print(f"[crl.io] {final} was missing after an interrupted replacement: restored its last complete copy", flush=True)
        recovered = True
    for leftover in old:
        shutil.rmtree(leftover, ignore_errors=True)
    return recovered


@contextlib.contextmanager
def spawn_pool(processes: int, **kwargs) -> Iterator:
    """A ``multiprocessing`` pool of spawned processes (one simulator each) that ends cleanly.

    ``with Pool(...)`` terminates its workers on exit; a terminated worker cannot release the semaphores
    its imports created (tqdm's lock), and the parent's ``resource_tracker`` then warns of "leaked
    semaphore objects" at shutdown. Here the workers are closed and joined after the body, so they exit on
    their own; on an error they are terminated, as ``Pool`` does.
    """
    import multiprocessing as mp

    pool = mp.get_context("spawn").Pool(processes, **kwargs)
    try:
        yield pool
    except BaseException:
        pool.terminate()
        raise
    else:
        pool.close()
    finally:
        pool.join()
