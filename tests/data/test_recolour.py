"""crl.data.recolour: the colour suite's cubes recoloured in frames and instructions together."""

import pytest
import torch
from tensordict import NonTensorStack, TensorDict

from crl import keys
from crl.data.recolour import CubeRecolour, rendered_chroma
from crl.envs.tasks import COLOR_RGBA, COLORS

CAMERA = (*keys.IMAGE_KEY, "base_camera")
TABLE, GREY, LIGHT = (203, 114, 65), (150, 150, 152), (30, 220, 30)  # the table's, the arm's and its hand's green light, as rendered


def scene(levels=(231, 148)) -> torch.Tensor:
    """A (3, 8, 8) frame: table everywhere, one column per cube colour (palette order) at each brightness, a grey pixel."""
    image = torch.tensor(TABLE, dtype=torch.uint8)[:, None, None].repeat(1, 8, 8)
    for c, colour in enumerate(COLORS):
        for row, level in enumerate(levels):
            image[:, row, c] = (rendered_chroma(COLOR_RGBA[colour]) * level).round().to(torch.uint8)
    image[:, 7, 7] = torch.tensor(GREY)
    image[:, 7, 6] = torch.tensor(LIGHT)
    return image


@pytest.fixture
def recolour():
    return CubeRecolour(COLOR_RGBA, share=1.0)


class TestCubeRecolour:
    def test_cube_pixels_are_labelled_by_colour_and_nothing_else_is(self, recolour):
        label = recolour.label(scene()[None])[0]
        for c in range(len(COLORS)):
            assert label[:2, c].tolist() == [c, c]  # lit and shaded
        assert (label[2:] == -1).all() and (label[:, 4:] == -1).all()  # table, arm and the hand's light

    def test_a_permutation_redraws_each_cube_in_its_image_colour_and_the_identity_changes_nothing(self, recolour):
        image = scene()[None]
        assert torch.equal(recolour.recolour(image, torch.arange(4)[None]), image)
        perm = torch.tensor([[2, 3, 0, 1]])  # red <-> blue, green <-> yellow
        out = recolour.recolour(image, perm)[0]
        for c in range(4):
            assert torch.equal(out[:, :2, c], image[0, :, :2, perm[0, c]])  # at both brightnesses
        assert torch.equal(out[:, 2:], image[0, :, 2:]) and torch.equal(out[:, :, 4:], image[0, :, :, 4:])

    def test_colour_words_are_rewritten_whole_and_together(self, recolour):
        perm = [2, 3, 0, 1]
        assert recolour.rewrite("stack the red cube on the yellow cube", perm) == "stack the blue cube on the green cube"
        assert recolour.rewrite("lift the blue cube to the goal", perm) == "lift the red cube to the goal"
        assert recolour.rewrite("grab the redder bluebell", perm) == "grab the redder bluebell"  # words, not parts of words

    def test_each_row_names_the_cube_at_the_place_its_old_words_named(self):
        """The invariant that keeps a row's action right: the cube now named lies where the named cube lay."""
        recolour, size = CubeRecolour(COLOR_RGBA, share=1.0), 48
        images = scene().expand(size, 3, 8, 8).clone()
        names = [COLORS[i % 4] for i in range(size)]
        batch = TensorDict({"observation": {"image": {"base_camera": images}}}, batch_size=[size])
        batch.set(keys.INSTRUCTION_KEY, NonTensorStack.from_list([f"pick up the {n} cube" for n in names]))
        out = recolour(batch, torch.Generator().manual_seed(0))
        texts = out.get_non_tensor(keys.INSTRUCTION_KEY)
        changed = 0
        for row, (old, text) in enumerate(zip(names, texts)):
            new = text.split()[3]
            column = COLORS.index(old)  # where the cube the row named lies
            assert recolour.label(out.get(CAMERA)[row : row + 1])[0, 0, column] == COLORS.index(new), (old, text)
            changed += new != old
        assert changed > size // 2  # 3 in 4 random permutations move a given colour

    def test_the_share_of_rows_recoloured_and_its_repeat_from_one_seed(self):
        recolour, size = CubeRecolour(COLOR_RGBA, share=0.25), 400
        make = lambda: TensorDict({"observation": {"image": {"base_camera": scene().expand(size, 3, 8, 8).clone()}}},  # noqa: E731
                                  batch_size=[size]).set_non_tensor(keys.INSTRUCTION_KEY, "pick up the red cube")
        first = recolour(make(), torch.Generator().manual_seed(1))
        touched = (first.get(CAMERA) != scene()).flatten(1).any(1).float().mean()
        assert 0.15 < float(touched) < 0.25  # 25% chosen, less the permutations that fix every colour seen (1 in 24)
        again = recolour(make(), torch.Generator().manual_seed(1))
        assert torch.equal(again.get(CAMERA), first.get(CAMERA))
        assert again.get_non_tensor(keys.INSTRUCTION_KEY) == first.get_non_tensor(keys.INSTRUCTION_KEY)

    def test_rows_of_tokens_pass_unchanged(self, recolour):
        batch = TensorDict({"tokens": torch.ones(4, 2)}, batch_size=[4]).set_non_tensor(keys.INSTRUCTION_KEY, "pick up the red cube")
        assert recolour(batch).get_non_tensor(keys.INSTRUCTION_KEY) == "pick up the red cube"

    def test_bad_settings_are_refused(self):
        with pytest.raises(ValueError, match=r"recolour share=0 must be in \(0, 1\]"):
            CubeRecolour(COLOR_RGBA, share=0)
        with pytest.raises(ValueError, match="tolerance=0.5 cannot tell every pair"):
            CubeRecolour(COLOR_RGBA, share=1.0, tolerance=0.5)
        with pytest.raises(ValueError, match="nothing to permute"):
            CubeRecolour({"red": COLOR_RGBA["red"]}, share=1.0)


@pytest.mark.slow  # ~15 s: the real simulator
def test_a_recoloured_frame_matches_the_scene_rendered_with_the_cubes_swapped():
    """Recolouring red <-> blue against the simulator's own frame of the same scene with the two cubes'
    poses exchanged: the cubes' shapes, faces and shadows are the same, only who is where differs."""
    from crl.envs import ManiSkillEnv

    env = ManiSkillEnv("PickRedCube", image_size=64)
    try:
        frame = env.reset(seed=1_000_003)[CAMERA]
        state = env._env.unwrapped.get_state_dict()
        actors = state["actors"]
        actors["red_cube"], actors["blue_cube"] = actors["blue_cube"].clone(), actors["red_cube"].clone()
        swapped = env.observe_state(state)[CAMERA]
    finally:
        env.close()
    recolour = CubeRecolour(COLOR_RGBA, share=1.0)
    label = recolour.label(frame[None])[0]
    assert [int((label == c).sum()) for c in range(4)] == pytest.approx([20] * 4, abs=15)  # each cube found, ~5 x 5 px
    out = recolour.recolour(frame[None], torch.tensor([[2, 1, 0, 3]]))[0]
    moved = label.eq(0) | label.eq(2)
    gap = (out.int() - swapped.int()).abs()
    assert int(gap[:, moved].max()) <= 8  # the ambient light the chroma model leaves out: ~5 of 255
    assert torch.equal(out[:, ~moved], frame[:, ~moved])
    assert float((swapped.int() - frame.int()).abs()[:, moved].float().mean()) > 50  # the swap is visible
