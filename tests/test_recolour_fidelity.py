"""experiments/recolour_fidelity.py: recoloured frames against the simulator's, on the real simulator."""

import json

import pytest

from tests.conftest import load_experiment


@pytest.fixture(scope="module")
def benchmark():
    return load_experiment("recolour_fidelity")


def test_bad_settings_are_refused_before_any_simulator(benchmark):
    with pytest.raises(ValueError, match=r"--task=PickCube: expected a colour-suite task, one of \['PickRedCube'"):
        benchmark.main(["--task", "PickCube"])
    with pytest.raises(ValueError, match="--scenes=0 must be >= 1"):
        benchmark.main(["--scenes", "0"])


@pytest.mark.slow  # ~20 s: one scene along the expert's first steps
def test_a_scene_recoloured_along_the_episode_matches_the_simulator(benchmark, tmp_path):
    out = tmp_path / "fidelity"
    result = benchmark.main(["--scenes", "1", "--steps", "0", "8", "--figure-rows", "2", "--out", str(out)])
    summary = result["summary"]
    assert summary["frames"] == 2 and summary["missed"] == 0 and summary["max_gap"] <= 8
    assert json.loads(out.with_suffix(".json").read_text())["summary"] == summary
    assert out.with_suffix(".png").stat().st_size > 0
