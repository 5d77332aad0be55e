"""benchmarks/instruction_embeddings.py and benchmarks/attention_named.py: their measures on known inputs,
and the cube positions they read off the simulator."""

import pytest
import torch

from tests.conftest import load_benchmark


@pytest.fixture(scope="module")
def embeddings():
    return load_benchmark("instruction_embeddings")


@pytest.fixture(scope="module")
def attention():
    return load_benchmark("attention_named")


class TestNearestTask:
    def test_vectors_at_their_own_task_score_one_and_swapped_ones_zero(self, embeddings):
        train = torch.eye(3).repeat_interleave(2, dim=0)  # two phrasings per task, task i along axis i
        tasks = [0, 0, 1, 1, 2, 2]
        held = torch.eye(3) + 0.1
        right = embeddings.score(train, tasks, held, [0, 1, 2])
        assert right["nearest_task_accuracy"] == 1.0 and right["margin"] > 0
        wrong = embeddings.score(train, tasks, held, [1, 2, 0])
        assert wrong["nearest_task_accuracy"] == 0.0 and wrong["margin"] < 0
        assert wrong["per_paraphrase_correct"] == [False, False, False]


class TestAttentionMass:
    def test_all_weight_on_one_patch_is_found_at_its_centre_only(self, attention):
        heat = torch.zeros(8, 8)
        heat[2, 5] = 1.0  # patch row 2, column 5 of 8-px patches: pixels 16-23 (rows), 40-47 (columns)
        assert attention.mass_near(heat, 64, (44.0, 20.0), radius=3.0) == pytest.approx(32 / 64)  # 6x6 pixels but the 4 corners
        assert attention.mass_near(heat, 64, (44.0, 20.0), radius=20.0) == pytest.approx(1.0)
        assert attention.mass_near(heat, 64, (10.0, 50.0), radius=4.0) == 0.0

    @pytest.mark.slow  # ~15 s: a colour scene in the real simulator
    def test_projected_cube_centres_show_the_cubes_colour(self, attention):
        from crl import keys
        from crl.envs import make_env
        from crl.envs.color_cubes import PALETTE

        env = make_env("PickRedCube", image_size=64)
        try:
            frame = env.reset(seed=1_000_001)[(*keys.IMAGE_KEY, "base_camera")]
            pixels = attention.cube_pixels(env, "base_camera")
        finally:
            env.close()
        assert "red" in pixels and len(pixels) == 3  # the named cube and two others; parked ones left out
        for colour, (u, v) in pixels.items():
            rgb = frame[:, int(v), int(u)].float()
            assert rgb.argmax() == torch.tensor(PALETTE[colour][:3]).argmax(), (colour, rgb.tolist())
