"""experiments/peg_hole_view.py: the hole's apparent size from geometry (checked on holes placed by hand)."""

import math

import pytest
import torch

from tests.conftest import load_experiment


@pytest.fixture(scope="module")
def benchmark():
    return load_experiment("peg_hole_view")


def test_a_hole_seen_along_its_axis_spans_its_diameter_and_one_seen_edge_on_nothing(benchmark):
    view = {"fov": 1.0, "eye": [0.0, -0.5, 0.1], "target": [0.0, 0.0, 0.1]}
    centre, r = torch.tensor([0.0, 0.0, 0.1]), 0.02
    focal = 64 / math.tan(0.5)  # 128 px
    head_on = benchmark.opening_pixels(view, [(centre, torch.tensor([0.0, 1.0, 0.0]), r)], 128)
    assert head_on["in_frame"] == 1 and head_on["median_px"] == pytest.approx(2 * r * focal / 0.5)
    edge_on = benchmark.opening_pixels(view, [(centre, torch.tensor([1.0, 0.0, 0.0]), r)], 128)
    assert edge_on["in_frame"] == 1 and edge_on["median_px"] == pytest.approx(0.0, abs=1e-6)
    behind = benchmark.opening_pixels(view, [(torch.tensor([0.0, -1.0, 0.1]), torch.tensor([0.0, 1.0, 0.0]), r)], 128)
    assert behind["in_frame"] == 0 and behind["median_px"] == 0.0  # out of frame: no pixels, however it faces


@pytest.mark.parametrize("argv, message", [
    (["--view", '{"fov": 0.6, "eye": [0, 0, 1]}'], "must be a JSON object with fov, eye and target"),
    (["--view", '{"fov": 0.6, "eye": [0, 1], "target": [0, 0, 0]}'], r"\['--view 1'\].eye=\[0, 1\] must be 3 numbers"),
    (["--view", '{"fov": 0.6, "eye": [0, 0, 1], "target": [0, 0, 0], "zoom": 2}'], r"unknown field\(s\) \['zoom'\]"),
    (["--scenes", "0"], "--scenes=0 and --frame-seeds=3 must be >= 1"),
])
def test_bad_input_is_refused_before_any_simulator(benchmark, argv, message):
    with pytest.raises(ValueError, match=message):
        benchmark.main(argv)
