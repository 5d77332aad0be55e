import importlib.util
import os
import warnings
from pathlib import Path

import pytest

# offline everywhere: nothing in the tests may reach a model hub or wandb's servers
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "offline")
warnings.filterwarnings("ignore", message="Failed to find system libvulkan")

if os.environ.get("PYTEST_XDIST_WORKER"):  # pytest -n 2: one torch thread per worker, so two workers share the two cores
    import torch

    torch.set_num_threads(1)

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def load_benchmark(name: str, folder: Path = BENCHMARKS):
    """``benchmarks/<name>.py`` as a module (the benchmarks are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(name, folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_experiment(name: str):
    """``experiments/<name>.py`` (a one-off research probe, a script like the benchmarks) as a module."""
    return load_benchmark(name, EXPERIMENTS)


SMOKE_DEMOS = dict(task="PickCube", num_demos=4, image_size=64, frame_stride=8)  # = configs/experiment/smoke.yaml (expert demos)


#: the smoke demos as crl builds them (``SMOKE_DEMOS``, 328 kB), committed so that the fast tier trains on real
#: expert demos without starting the simulator; the slow tier checks a fresh build makes the same cache
#: (tests/data/test_dataset.py::TestCommittedSmokeCache)
FIXTURE_DEMOS = Path(__file__).resolve().parent / "fixtures" / "demos"


@pytest.fixture(scope="session")
def demo_root(tmp_path_factory):
    """A demo cache root shared by the whole session (each cache is made once), holding a copy of the
    committed smoke cache (tests may write beside it, never into the repository)."""
    import shutil

    root = tmp_path_factory.mktemp("demos")
    for cache in FIXTURE_DEMOS.iterdir():
        shutil.copytree(cache, root / cache.name)
    return root


@pytest.fixture(scope="session")
def smoke_cache(demo_root):
    """The smoke demos' cache (found in ``demo_root``: the committed copy, built only if it is stale)."""
    from crl.data.dataset import DemoDatasetSpec, build_demo_dataset

    return build_demo_dataset(DemoDatasetSpec(**SMOKE_DEMOS), demo_root)
