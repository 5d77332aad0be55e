"""Pictures of a policy at work: episode videos with the instruction written on them, and the
compressor's attention (STC and SRC) overlaid on camera frames, as in the paper's figures."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from PIL import Image, ImageDraw
from tensordict import TensorDict

from crl import keys
from crl.evaluation import EpisodeRecording
from crl.io import save_figure
from crl.modules.policy import CompressorVLAPolicy

__all__ = ["wrap_text", "caption_lines", "video_frames", "write_video", "attention_maps", "attention_figure"]

PANEL = 256  # pixels per side of each view in a video (64 px policy frames are enlarged to it)
FONT_SIZE = 13
LINE = FONT_SIZE + 4  # pixels per caption line


def _font():
    from PIL import ImageFont

    return ImageFont.load_default(size=FONT_SIZE)


def wrap_text(text: str, width: int, font=None) -> list[str]:
    """``text`` in lines no wider than ``width`` pixels, broken only between words (a single word
    wider than the line gets a line of its own rather than being cut)."""
    font = font or _font()
    lines: list[str] = []
    for word in text.split():
        if lines and font.getlength(f"{lines[-1]} {word}") <= width:
            lines[-1] = f"{lines[-1]} {word}"
        else:
            lines.append(word)
    return lines or [""]


def caption_lines(instruction: str, step: int, steps: int, flags: dict[str, bool]) -> list[str]:
    """What a video frame says: the instruction, the step, success so far and the subgoals reached."""
    reached = [name for name, value in flags.items() if value and name != "success"]
    return [instruction,
            f"step {step}/{steps}   success: {'yes' if flags.get('success') else 'not yet'}",
            "subgoals reached: " + (", ".join(reached) if reached else "none yet")]


def video_frames(recording: EpisodeRecording, instruction: str) -> list[np.ndarray]:
    """The frames of a video of ``recording``: the human view (where rendered) beside each of the
    policy's cameras enlarged to the same size, names above, a caption below. Every frame has the
    same size, a multiple of 16 pixels (what MP4 encoders want)."""
    panels = ([("human view", recording.human.numpy())] if recording.human is not None else []) + [
        (f"policy input: {name}, {f.shape[-1]} px", f.permute(0, 2, 3, 1).numpy()) for name, f in recording.cameras.items()]
    font = _font()
    width = PANEL * len(panels)
    steps = len(recording) - 1
    texts = [[line for text in caption_lines(instruction, t, steps, recording.flags[t] if recording.flags else {})
              for line in wrap_text(text, width - 8, font)] for t in range(steps + 1)]
    header = LINE
    height = header + PANEL + LINE * max(len(t) for t in texts) + 4
    height += -height % 16
    out = []
    for t in range(steps + 1):
        canvas = Image.new("RGB", (width, height), "black")
        draw = ImageDraw.Draw(canvas)
        for i, (name, frames) in enumerate(panels):
            canvas.paste(Image.fromarray(frames[t]).resize((PANEL, PANEL), Image.NEAREST), (i * PANEL, header))
            draw.text((i * PANEL + 4, 2), name, fill="white", font=font)
        for j, line in enumerate(texts[t]):
            draw.text((4, header + PANEL + 2 + j * LINE), line, fill="white", font=font)
        out.append(np.asarray(canvas))
    return out


def write_video(recording: EpisodeRecording, instruction: str, path: str | os.PathLike, fps: int = 20) -> Path:
    """A captioned video of ``recording`` (:func:`video_frames`), MP4 or GIF by ``path``'s suffix,
    written atomically."""
    import imageio.v2 as imageio

    path = Path(path)
    if path.suffix not in (".mp4", ".gif"):
        raise ValueError(f"video path {path}: expected a .mp4 or .gif file")
    frames = video_frames(recording, instruction)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    if path.suffix == ".gif":
        imageio.mimsave(tmp, frames, duration=1000 / fps, loop=0)
    else:
        imageio.mimsave(tmp, frames, fps=fps, codec="libx264", quality=8, macro_block_size=16)
    os.replace(tmp, path)
    return path


def attention_maps(policy: CompressorVLAPolicy, frames: dict[str, torch.Tensor], instruction: str) -> dict[str, torch.Tensor]:
    """Where the compressor looks, per camera, as patch-grid maps (H, W) summing to 1.

    STC: the attention of its k queries over the patches, averaged over queries. SRC: each
    window's attention over its own w*w patches, placed back on the grid (each window sums to
    1, so the map is renormalised over the whole grid).
    """
    encoder = type(policy.encoder)(policy.model, return_attention=True)
    td = TensorDict({"observation": {"image": {c: f for c, f in frames.items()}}, keys.INSTRUCTION_KEY: instruction}, batch_size=[])
    with torch.no_grad():
        out = encoder(td)
    grid = policy.model.vision_tower.grid
    maps = {}
    if keys.STC_ATTENTION_KEY in out.keys(True):
        stc = out[keys.STC_ATTENTION_KEY].mean(-2)  # (cameras, N)
        maps["stc"] = stc.reshape(-1, *grid)
    if keys.SRC_ATTENTION_KEY in out.keys(True):
        w = policy.config.compressor.w
        src = out[keys.SRC_ATTENTION_KEY]  # (cameras, windows, w*w)
        cams = src.shape[0]
        src = src.reshape(cams, grid[0] // w, grid[1] // w, w, w).permute(0, 1, 3, 2, 4).reshape(cams, *grid)
        maps["src"] = src / src.sum((-2, -1), keepdim=True)
    return maps


def _overlay(frame: np.ndarray, heat: torch.Tensor) -> np.ndarray:
    import matplotlib

    size = frame.shape[:2]
    heat = torch.nn.functional.interpolate(heat[None, None], size=size, mode="nearest")[0, 0]
    heat = (heat - heat.min()) / (heat.max() - heat.min() + 1e-12)
    colour = matplotlib.colormaps["jet"](heat.numpy())[..., :3] * 255
    return (0.5 * frame + 0.5 * colour).astype(np.uint8)


def attention_figure(policy: CompressorVLAPolicy, frames: dict[str, torch.Tensor], instructions: Sequence[str],
                     path: str | os.PathLike, title: str = "") -> Path:
    """One PNG: the first camera's frame itself (left column) and, for each instruction (the other
    columns), the STC and SRC maps (rows) overlaid on it, each panel ~350 px so that a 4 cm cube is
    visible. Two instructions over the same scene show what guidance changes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    camera = policy.config.cameras[0]
    frame = frames[camera].permute(1, 2, 0).numpy()
    per_instruction = [attention_maps(policy, frames, text) for text in instructions]
    kinds = [k for k in ("stc", "src") if k in per_instruction[0]]
    if not kinds:
        raise ValueError(f"compressor variant {policy.config.compressor.variant!r} has no attention to draw")
    cols = 1 + len(instructions)
    fig, axes = plt.subplots(len(kinds), cols, figsize=(3.2 * cols, 3.5 * len(kinds)), squeeze=False)
    for row, kind in enumerate(kinds):
        axes[row][0].imshow(frame, interpolation="nearest")
        axes[row][0].set_title(f"{camera}, {frame.shape[1]} px", fontsize=8)
        for col, (text, maps) in enumerate(zip(instructions, per_instruction), start=1):
            axes[row][col].imshow(_overlay(frame, maps[kind][0]), interpolation="nearest")
            axes[row][col].set_title(f"{kind.upper()}: " + "\n".join(wrap_text(text, 230)), fontsize=7)
    for ax in axes.flat:
        ax.set_axis_off()
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)
