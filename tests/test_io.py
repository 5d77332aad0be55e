"""crl.io: results file names keep their dots; atomic writes leave no temporary file; a staged directory
replaces the old one only when complete; a spawned pool ends without leaking its semaphores."""

import subprocess
import sys
from pathlib import Path

import pytest

from crl.io import save_figure, staged_directory, with_extension, write_text_atomic


def test_a_results_stem_keeps_its_dots():
    assert with_extension(Path("out/correction-PickCube-share0.1"), ".json") == Path("out/correction-PickCube-share0.1.json")
    assert with_extension("out/ablation", ".md") == Path("out/ablation.md")


def test_a_stem_given_with_its_extension_is_not_doubled():
    assert with_extension("out/x.json", ".md") == Path("out/x.md")
    assert with_extension("out/x.md", ".json") == Path("out/x.json")


def test_an_atomic_write_leaves_only_the_file(tmp_path):
    path = write_text_atomic(tmp_path / "a" / "r.json", "{}")
    assert path.read_text() == "{}" and [p.name for p in path.parent.iterdir()] == ["r.json"]


def test_a_staged_directory_replaces_the_old_one_only_when_its_block_completes(tmp_path):
    final = tmp_path / "cache" / "model"
    with staged_directory(final) as staging:
        (staging / "weights").write_text("old")
    with pytest.raises(RuntimeError, match="cut off"):
        with staged_directory(final) as staging:
            (staging / "weights").write_text("new")
            raise RuntimeError("cut off")
    assert (final / "weights").read_text() == "old"  # the failed write left the old copy as it was
    assert [p.name for p in final.parent.iterdir()] == ["model"]  # and no staging directory behind
    with staged_directory(final) as staging:
        (staging / "weights").write_text("new")
    assert (final / "weights").read_text() == "new" and [p.name for p in final.parent.iterdir()] == ["model"]


def test_a_saved_figure_replaces_the_old_file_whole_and_is_closed(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = tmp_path / "plots" / "curve.png"
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    assert save_figure(fig, path) == path
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in path.parent.iterdir()] == ["curve.png"]  # no temporary file left beside it
    assert not plt.fignum_exists(fig.number)


POOL_SCRIPT = """
import sys, tqdm
from crl.io import spawn_pool

def work(i):
    tqdm.tqdm.get_lock()  # a semaphore in the worker, as the evaluation's and the demo pipeline's imports make
    return i

if __name__ == "__main__":
    if sys.argv[1] == "spawn_pool":
        with spawn_pool(2) as pool:
            print(sum(pool.map(work, range(4))))
    else:
        import multiprocessing as mp
        with mp.get_context("spawn").Pool(2) as pool:
            print(sum(pool.map(work, range(4))))
"""


@pytest.mark.parametrize("pool, leaks", [("spawn_pool", False), ("Pool", True)])
def test_a_spawn_pool_ends_without_leaked_semaphores(tmp_path, pool, leaks):
    """``with Pool`` terminates its workers and the resource tracker warns at shutdown (the warning ``make
    bc`` ended with); :func:`spawn_pool` joins them and nothing is reported."""
    script = tmp_path / "pool_script.py"
    script.write_text(POOL_SCRIPT)
    result = subprocess.run([sys.executable, str(script), pool], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert result.returncode == 0 and result.stdout.strip() == "6", result.stderr
    if leaks and "resource_tracker" not in result.stderr:  # the control: a terminated pool leaks only when its
        # workers still hold their semaphores at termination, which depends on timing
        pytest.skip("the terminated Pool's workers released their semaphores first this time (the control is racy)")
    assert ("resource_tracker" in result.stderr) is leaks, result.stderr
