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
from crl.modules.policy import CompressorVLAPolicy

__all__ = ["caption", "write_video", "attention_maps", "attention_figure"]

SCALE = 4  # 64 px frames are small to look at


def caption(frame: np.ndarray, text: str, scale: int = SCALE) -> np.ndarray:
    """An (H, W, 3) uint8 frame, enlarged ``scale`` times, with ``text`` on a strip below it."""
    image = Image.fromarray(frame).resize((frame.shape[1] * scale, frame.shape[0] * scale), Image.NEAREST)
    strip = 14 * (1 + len(text) * 6 // image.width)
    canvas = Image.new("RGB", (image.width, image.height + strip), "black")
    canvas.paste(image, (0, 0))
    draw = ImageDraw.Draw(canvas)
    per_line = max(1, image.width // 6)
    for i in range(0, len(text), per_line):
        draw.text((2, image.height + 1 + 14 * (i // per_line)), text[i : i + per_line], fill="white")
    return np.asarray(canvas)


def write_video(frames: Sequence[np.ndarray], text: str, path: str | os.PathLike, fps: int = 20) -> Path:
    """Captioned frames as an animated GIF (no codec needed), written atomically."""
    import imageio.v2 as imageio

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    imageio.mimsave(tmp, [caption(f, text) for f in frames], duration=1 / fps, loop=0)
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
    """One PNG: for each instruction (columns), the frame with the STC and SRC maps overlaid (rows),
    for the first camera. Two instructions over the same scene show what guidance changes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    camera = policy.config.cameras[0]
    frame = frames[camera].permute(1, 2, 0).numpy()
    per_instruction = [attention_maps(policy, frames, text) for text in instructions]
    kinds = [k for k in ("stc", "src") if k in per_instruction[0]]
    if not kinds:
        raise ValueError(f"compressor variant {policy.config.compressor.variant!r} has no attention to draw")
    fig, axes = plt.subplots(len(kinds), len(instructions), figsize=(3.2 * len(instructions), 3.4 * len(kinds)), squeeze=False)
    for col, (text, maps) in enumerate(zip(instructions, per_instruction)):
        for row, kind in enumerate(kinds):
            ax = axes[row][col]
            ax.imshow(_overlay(frame, maps[kind][0]))
            ax.set_axis_off()
            ax.set_title(f"{kind.upper()}: {text[:40]}" + ("..." if len(text) > 40 else ""), fontsize=7)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path
