"""Permute the colour suite's cube colours in a training row: its frames and its instruction together.

The colour suite's policies memorise scenes instead of learning which cube a colour word names:
with 150 scenes a policy follows the instruction on its own demo scenes (51% first-chunk top-1) and
not on new ones (chance), and only 600 scenes moved held-out following off chance (38% at 3,000
steps; ``benchmarks/results/instruction_following-colorpick.json``). Scenes cost expert episodes and
rendering; a colouring costs nothing. A row recoloured by a permutation ``pi`` of the palette (every red
pixel of a cube made ``pi(red)``, ...) with each colour word of its instruction replaced by its image
under ``pi`` is another valid row: the same layout, the same arm, the same action chunk, the cube the
instruction names still the one the chunk goes to. Twenty-four colourings of each layout leave no layout whose target can be
memorised without reading the cube's colour.

It can be exact because the suite's cubes are flat primitives: the CPU renderer draws a cube
pixel as its colour's gamma-encoded chroma times one brightness (lit faces ~0.9, shaded ~0.58 of
full scale: yellow ``(231, 214, 5)`` and ``(148, 137, 3)``), with no texture, and nothing else in
the scene (the wooden table, the white and grey arm, the green lights of its hand at a distance
of 0.14) has a chroma as near one of them. A pixel is a cube's if its chroma (the pixel over its
largest channel) lies within :attr:`tolerance` of that colour's; it is redrawn as the new colour's
chroma times its brightness (what the model misses: ~5 units of 255 of ambient light on a lit
face's dark channels). Checked against the simulator's render of the same state with the cubes
moved to each other's poses (``tests/data/test_recolour.py``, ``experiments/recolour_fidelity.py``:
at most 6 of 255 on a recoloured pixel).

Measured (docs/experiments/2026-12-25-instruction-suite-record.md): from the first step it does not teach the rule.
With every row recoloured the policy never uses the instruction (the probe's loss the same under any
instruction through 8,000 steps). Switched on after the plain rows have given the words a path into the
chunk (``curriculum.recolour_from``: from step 1,500 of the grounding probe's 4,000,
``benchmarks/results/grounding_probe-plateau.json``), it does:
98% first-chunk top-1 on held-out scenes, against 38% for the plain rows alone.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import torch
from tensordict import NonTensorStack, TensorDictBase

from crl import keys
from crl.data.instructions import row_instructions, whole_words

__all__ = ["CubeRecolour", "rendered_chroma"]

#: the CPU renderer's output encoding: a linear value ``v`` is drawn as ``v ** (1 / GAMMA)``
GAMMA = 2.2


def rendered_chroma(rgba: Sequence[float]) -> torch.Tensor:
    """A cube colour as rendered, over its largest channel: ``(3,)`` in [0, 1]. Linear RGBA in."""
    rgb = torch.tensor(rgba[:3], dtype=torch.float32) ** (1 / GAMMA)
    return rgb / rgb.max()


class CubeRecolour:
    """Recolour a random share of a batch's rows by a random permutation of the cube colours.

    ``__call__(batch, generator)`` takes a sampled batch whose rows hold frames under
    ``("observation", "image", <camera>)`` (uint8, (B, 3, H, W)) and their instructions as text
    under ``language_instruction``, and returns it with each chosen row's frames and colour words
    permuted together, changed in place (a sampled batch is the sampler's own copy of its rows).
    A batch without frames (rows of visual tokens) is returned as it is: tokens cannot be recoloured.

    Example:
        >>> recolour = CubeRecolour(COLOR_RGBA, share=0.5)
        >>> batch = recolour(batch, torch.Generator().manual_seed(0))

    Args:
        palette: colour name -> linear RGBA of the cubes (``crl.envs.tasks.COLOR_RGBA``); the names
            are the words the instructions use for them (a colour named by another word, e.g. a
            held-out synonym, is not rewritten: recolour training phrasings only).
        share: each row's chance of being recoloured, in (0, 1]; a chosen row takes one of the
            ``len(palette)!`` permutations uniformly (the identity among them).
        tolerance: the largest per-channel gap between a pixel's chroma and a colour's for the
            pixel to be that colour's cube. The cubes' pixels lie within 0.03 of their colour's; the
            arm's hand shows a few green pixels at ~0.14 from the cubes' green (``(30, 220, 30)``),
            which 0.15 recoloured (``experiments/recolour_fidelity.py``: a gap of 190 on one pixel).
        min_level: darker pixels (largest channel below this, of 255) are left alone: their chroma
            is too coarse to say whose they are.
    """

    def __init__(self, palette: Mapping[str, Sequence[float]], share: float, *, tolerance: float = 0.1, min_level: int = 48):
        if not 0.0 < share <= 1.0:
            raise ValueError(f"recolour share={share} must be in (0, 1] (0 turns recolouring off: build none)")
        if len(palette) < 2:
            raise ValueError(f"a palette of {len(palette)} colour(s) {list(palette)} has nothing to permute")
        self.names = tuple(palette)
        self.chroma = torch.stack([rendered_chroma(rgba) for rgba in palette.values()])  # (C, 3)
        gaps = (self.chroma[:, None] - self.chroma[None]).abs().amax(-1) + 2 * torch.eye(len(palette))
        if gaps.min() <= 2 * tolerance:
            raise ValueError(f"tolerance={tolerance} cannot tell every pair of {list(palette)} apart: their rendered "
                             f"chromas differ by {gaps.min():.3f} at least (needs > 2 x tolerance)")
        self.share, self.tolerance, self.min_level = share, tolerance, min_level
        self._words = whole_words(self.names)

    def label(self, images: torch.Tensor) -> torch.Tensor:
        """Which colour's cube each pixel shows: (B, 3, H, W) uint8 -> (B, H, W) long, -1 for none."""
        level = images.amax(1, keepdim=True).float()  # (B, 1, H, W): the brightness
        chroma = images.float() / level.clamp_min(1.0)  # (B, 3, H, W)
        gap = (chroma[:, None] - self.chroma[None, :, :, None, None]).abs().amax(2)  # (B, C, H, W)
        closest, which = gap.min(1)  # (B, H, W)
        return torch.where((closest <= self.tolerance) & (level[:, 0] >= self.min_level), which, -1)

    def recolour(self, images: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
        """Each row's cube pixels of colour ``c`` drawn as colour ``perm[row, c]``.

        ``images`` (B, 3, H, W) uint8, ``perm`` (B, C) long (row ``b``'s permutation of the colour indices).
        """
        label = self.label(images)  # (B, H, W)
        old = label.clamp_min(0)
        new = torch.gather(perm, 1, old.flatten(1)).view_as(old)  # (B, H, W)
        drawn = self.chroma[new].permute(0, 3, 1, 2) * images.amax(1, keepdim=True).float()  # (B, 3, H, W)
        changed = ((label >= 0) & (new != old))[:, None]  # a colour mapped to itself keeps its pixels exactly
        return torch.where(changed, drawn.round().clamp(0, 255).to(torch.uint8), images)

    def rewrite(self, text: str, perm: Sequence[int]) -> str:
        """``text`` with every colour word replaced by its image under ``perm`` (colour indices)."""
        return self._words.sub(lambda m: self.names[perm[self.names.index(m.group(0))]], text)

    def __call__(self, batch: TensorDictBase, generator: torch.Generator | None = None) -> TensorDictBase:
        cameras = [key for key in batch.keys(True, True) if isinstance(key, tuple) and key[:2] == keys.IMAGE_KEY]
        if not cameras:  # rows of visual tokens
            return batch
        size, colours = batch.shape[0], len(self.names)
        chosen = torch.rand(size, generator=generator) < self.share
        perm = torch.arange(colours).expand(size, colours).clone()
        if chosen.any():
            perm[chosen] = torch.argsort(torch.rand(int(chosen.sum()), colours, generator=generator), dim=1)
        rows = chosen.nonzero().flatten()
        for key in cameras:
            images = batch.get(key)
            images[rows] = self.recolour(images[rows], perm[rows])
        texts = row_instructions(batch)
        for row in rows.tolist():
            texts[row] = self.rewrite(texts[row], perm[row].tolist())
        batch.set(keys.INSTRUCTION_KEY, NonTensorStack.from_list(texts))
        return batch
