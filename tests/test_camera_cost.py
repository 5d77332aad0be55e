"""benchmarks/camera_cost.py: each row renders the cameras it names, on the real simulator."""

import json

import pytest

from tests.conftest import load_benchmark


@pytest.fixture(scope="module")
def benchmark():
    return load_benchmark("camera_cost")


def test_bad_counts_are_refused_before_any_simulator(benchmark):
    with pytest.raises(ValueError, match="--steps=0 and --repeats=1 must be >= 1"):
        benchmark.main(["--task", "PickCube", "--steps", "0", "--repeats", "1"])


def test_the_two_arm_rows_add_each_wrist_camera_then_both(benchmark):
    rows = benchmark.camera_sets("TwoRobotStackCube")
    assert [r["name"] for r in rows] == ["state", "base", "wrist arms, base read", "+ panda_wristcam-0-hand_camera",
                                         "+ panda_wristcam-1-hand_camera", "+ every wrist"]
    assert rows[-1]["cameras"] == ["base_camera", "panda_wristcam-0-hand_camera", "panda_wristcam-1-hand_camera"]


def test_a_camera_crl_adds_to_the_scene_is_a_row_beside_the_wrists(benchmark):
    rows = benchmark.camera_sets("PegInsertionSide")
    assert [r["name"] for r in rows][-2:] == ["+ hand_camera", "+ hole_camera"]
    assert rows[-1] == {"name": "+ hole_camera", "obs_mode": "rgb", "robot_uids": None, "cameras": ["base_camera", "hole_camera"]}


@pytest.mark.slow  # ~1 min: four simulator processes
def test_each_row_reads_the_cameras_it_names(benchmark, tmp_path):
    out = tmp_path / "cost.json"
    result = benchmark.main(["--task", "PickCube", "--steps", "3", "--repeats", "1", "--out", str(out)])
    images = {r["name"]: r["images"] for r in result["rows"]}
    assert images == {"state": [], "base": ["base_camera"], "wrist arms, base read": ["base_camera"],
                      "+ hand_camera": ["base_camera", "hand_camera"]}
    assert all(r["ms_per_step"] > 0 for r in result["rows"]) and result["rows"][1]["x_base"] == pytest.approx(1.0)
    assert json.loads(out.read_text())["rows"][0]["name"] == "state"
    assert "| + hand_camera | base_camera, hand_camera |" in out.with_suffix(".md").read_text()
