"""Videos and captions a person watches: the human view beside the policy's, words never cut."""

import imageio.v2 as imageio
import numpy as np
import pytest
import torch

from crl.evaluation import EpisodeRecording
from crl.visualize import PANEL, _font, caption_lines, video_frames, wrap_text, write_video

INSTRUCTION = "with both arms, bring the red cube to the goal and hold it there without dropping it"


def recording(steps=6, human=True):
    """An episode as evaluate() records it: a moving square in both views, subgoals reached on the way."""
    policy, view = torch.zeros(steps + 1, 3, 64, 64, dtype=torch.uint8), torch.zeros(steps + 1, 256, 256, 3, dtype=torch.uint8)
    for t in range(steps + 1):
        policy[t, 0, 8 * t : 8 * t + 8, 10:20] = 255
        view[t, 30 * t : 30 * t + 30, 40:80, 1] = 255
    flags = [{}] + [{"is_grasped": t >= 2, "success": t >= 5} for t in range(1, steps + 1)]
    return EpisodeRecording(seed=7, cameras={"base_camera": policy}, human=view if human else None, flags=flags)


class TestCaptions:
    @pytest.mark.parametrize("width", [60, 150, 400])
    def test_lines_fit_and_no_word_is_cut(self, width):
        lines = wrap_text(INSTRUCTION, width)
        assert " ".join(lines).split() == INSTRUCTION.split()  # every word whole, in order
        font = _font()
        for line in lines:
            assert font.getlength(line) <= width or " " not in line  # only a lone over-long word may overflow
        assert len(lines) > 1

    def test_a_frame_says_step_success_and_subgoals(self):
        assert caption_lines("pick", 3, 50, {"is_grasped": True, "is_obj_placed": False, "success": False}) == [
            "pick", "step 3/50   success: not yet", "subgoals reached: is_grasped"]
        assert caption_lines("pick", 0, 50, {})[1:] == ["step 0/50   success: not yet", "subgoals reached: none yet"]
        assert caption_lines("pick", 9, 50, {"success": True})[1] == "step 9/50   success: yes"


class TestVideo:
    def test_human_view_beside_the_policy_view(self):
        frames = video_frames(recording(), INSTRUCTION)
        assert len(frames) == 7
        height, width, _ = frames[0].shape
        assert width == 2 * PANEL and height % 16 == 0 and height > PANEL
        assert all(f.shape == frames[0].shape for f in frames)  # one size for the whole video
        # the human view on the left (its green square), the policy's 64 px frame enlarged on the right (red)
        first = frames[1]
        assert first[:, :PANEL, 1].max() == 255 and first[:, PANEL:, 0].max() == 255
        # the caption changes as the episode goes: step and subgoals
        assert not np.array_equal(frames[1][PANEL + 20 :], frames[5][PANEL + 20 :])

    def test_without_a_human_view_only_the_policy_views(self):
        assert video_frames(recording(human=False), "pick")[0].shape[1] == PANEL

    def test_mp4_and_gif_written_and_readable(self, tmp_path):
        mp4 = write_video(recording(), INSTRUCTION, tmp_path / "episode.mp4")
        frames = imageio.mimread(mp4)
        assert len(frames) == 7 and frames[0].shape[1] == 2 * PANEL
        gif = write_video(recording(), INSTRUCTION, tmp_path / "episode.gif", fps=20)
        assert len(imageio.mimread(gif)) == 7
        from PIL import Image

        assert Image.open(gif).info["duration"] == 50  # ms per frame at 20 fps
        assert sorted(p.name for p in tmp_path.iterdir()) == ["episode.gif", "episode.mp4"]  # no temporary left

    def test_other_formats_refused(self, tmp_path):
        with pytest.raises(ValueError, match=r"expected a \.mp4 or \.gif file"):
            write_video(recording(), "pick", tmp_path / "episode.avi")
        assert not list(tmp_path.iterdir())
