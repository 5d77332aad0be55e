"""Does the compressor look at the cube the instruction names? Attention mass on each cube, per instruction.

    python experiments/attention_named.py --checkpoint runs/bc/ColorSuite-stc_src-seed0 [more runs ...]
        [--scenes 40] [--instructions train|heldout] [--output outputs/benchmarks/attention_named.json]

Scenes are the colour suite's pick tasks at reset (four cubes on the table since the v2 scenes, three
before; seeds from the evaluation base, disjoint from the demos), ``--scenes`` of them split over the four tasks. For each scene and each
cube on the table, the policy is given the instruction naming that cube (``Pick<Colour>Cube``'s first
phrasing of the set), and the STC map (its k queries' attention averaged over queries) and the SRC map
(each window's attention over its w x w patches) are read on the same frame. Each cube's mass is
the map's weight within ``--radius`` pixels of the cube's centre, projected through the camera's
intrinsics and extrinsics. Printed per checkpoint and map:

- share: the named cube's mass over the cubes' masses (chance 1/4 with four cubes: a map that ignores
  the instruction gives every cube the same mass whichever is named);
- top-1: how often the named cube has the most mass of them (chance 1/4);
- change: half the L1 distance between the maps of two instructions on the same frame (0: the
  instruction changes nothing, as for ``no_guidance``; 1: disjoint maps);
- reliance: does the action decoder read that map's tokens? The mean absolute change of the first
  chunk (normalised action units, as the trainer's ``instruction_effect``) when that group's tokens
  (STC's k, or SRC's windows) come from the next scene under the same instruction, the state and
  the other tokens this scene's; ``all`` swaps every visual token (the whole image's effect). A group
  the decoder ignores scores ~0 however its map looks.

Writes JSON and, per checkpoint, one PNG of the first scene under its three instructions.
"""

from __future__ import annotations

import argparse
import json
import sys
from itertools import combinations
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from crl import keys  # noqa: E402
from crl.envs import get_task, make_env  # noqa: E402
from crl.envs.tasks import color_tasks  # noqa: E402
from crl.evaluation import EVAL_SEED_BASE, policy_env_kwargs  # noqa: E402
from crl.io import write_text_atomic  # noqa: E402
from crl.modules import CompressorVLAPolicy  # noqa: E402
from crl.pipeline import resolve_policy_dir  # noqa: E402
from crl.visualize import attention_figure, attention_maps  # noqa: E402

PICK_TASKS = tuple(name for name in color_tasks() if name.startswith("Pick"))  # one per palette colour


def cube_pixels(env, camera: str) -> dict[str, tuple[float, float]]:
    """``{colour: (u, v)}`` image coordinates (column, row) of the centres of the cubes on the table."""
    base = env._env.unwrapped
    params = base.scene.sensors[camera].get_params()
    intrinsic, extrinsic = params["intrinsic_cv"][0], params["extrinsic_cv"][0]  # (3, 3), (3, 4): world -> camera (OpenCV)
    pixels = {}
    for colour, cube in base.cubes.items():
        p = cube.pose.p[0]
        if p[2] < 0:  # parked below the table: not in this scene
            continue
        uvw = intrinsic @ (extrinsic @ torch.cat([p, torch.ones(1)]))
        pixels[colour] = (float(uvw[0] / uvw[2]), float(uvw[1] / uvw[2]))
    return pixels


def mass_near(heat: torch.Tensor, image_size: int, uv: tuple[float, float], radius: float) -> float:
    """Weight of a patch-grid map (H, W) summing to 1 within ``radius`` pixels of ``uv``."""
    per_pixel = torch.nn.functional.interpolate(heat[None, None], size=(image_size, image_size), mode="nearest")[0, 0]
    per_pixel = per_pixel / per_pixel.sum()
    rows, cols = torch.meshgrid(torch.arange(image_size) + 0.5, torch.arange(image_size) + 0.5, indexing="ij")
    disk = (cols - uv[0]) ** 2 + (rows - uv[1]) ** 2 <= radius**2
    return float(per_pixel[disk].sum())


def token_groups(policy: CompressorVLAPolicy) -> dict[str, slice]:
    """Where each map's tokens sit among one image's compressed tokens: STC's k first, then SRC's windows."""
    compressor, groups, start = policy.model.compressor, {}, 0
    if compressor.stc is not None:
        groups["stc"] = slice(0, compressor.stc.num_queries)
        start = compressor.stc.num_queries
    if compressor.src is not None:
        groups["src"] = slice(start, policy.model.tokens_per_image)
    return groups


def token_reliance(policy: CompressorVLAPolicy, scenes: list[dict]) -> dict[str, float]:
    """Chunk change when a group's tokens come from the next scene (same instruction); ``scenes``:
    per scene ``{colour: (tokens (1, T, D), state (1, S), instruction)}``."""
    groups = {**token_groups(policy), "all": slice(None)}
    changes: dict[str, list[float]] = {name: [] for name in groups}
    for i, scene in enumerate(scenes):
        other = scenes[(i + 1) % len(scenes)]
        for colour in scene.keys() & other.keys():
            tokens, state, instruction = scene[colour]
            own = policy.model.decode(tokens, state, [instruction])
            for name, where in groups.items():
                mixed = tokens.clone()
                mixed[:, where] = other[colour][0][:, where]
                changes[name].append(float((policy.model.decode(mixed, state, [instruction]) - own).abs().mean()))
    return {name: sum(v) / len(v) for name, v in changes.items() if v}


def measure(policy: CompressorVLAPolicy, scenes: int, which: str, radius: float, figure: Path | None) -> dict:
    camera = policy.config.cameras[0]
    size = policy.config.vision.image_size
    named = color_tasks()
    phrase = {named[t][0]: get_task(t).phrasings(which)[0] for t in PICK_TASKS}  # colour -> its pick instruction
    per_kind: dict[str, dict[str, list[float]]] = {}
    encoded: list[dict] = []  # per scene, for token_reliance
    for t, task in enumerate(PICK_TASKS):
        env = make_env(task, image_size=size, cameras=[camera], **policy_env_kwargs(policy))
        try:
            for index in range(t, scenes, len(PICK_TASKS)):  # scenes split over the tasks, seeds all distinct
                td = env.reset(seed=EVAL_SEED_BASE + index)
                frames = {camera: td[(*keys.IMAGE_KEY, camera)]}
                pixels = cube_pixels(env, camera)
                colours = sorted(pixels)
                maps = {c: attention_maps(policy, frames, phrase[c]) for c in colours}
                state = td[keys.STATE_KEY][None] if policy.config.proprio_dim else None
                encoded.append({c: (policy.model.encode({camera: frames[camera][None]}, [phrase[c]])[0], state, phrase[c])
                                for c in colours})
                for kind in maps[colours[0]]:
                    stats = per_kind.setdefault(kind, {"share": [], "top1": [], "change": []})
                    for c in colours:
                        heat = maps[c][kind][0]
                        masses = {other: mass_near(heat, size, pixels[other], radius) for other in colours}
                        total = sum(masses.values())
                        stats["share"].append(masses[c] / total if total > 0 else 1 / len(colours))
                        stats["top1"].append(float(max(masses, key=masses.get) == c))
                    for a, b in combinations(colours, 2):
                        stats["change"].append(float(0.5 * (maps[a][kind][0] - maps[b][kind][0]).abs().sum()))
                if figure is not None and index == 0:
                    attention_figure(policy, frames, [phrase[c] for c in colours], figure,
                                     title=f"{task} seed {EVAL_SEED_BASE + index}: the same frame, one instruction per cube")
        finally:
            env.close()
    reliance = token_reliance(policy, encoded) if len(encoded) > 1 else {}
    return {kind: {name: sum(v) / len(v) for name, v in stats.items()} | {"pairs": len(stats["share"]), "reliance": reliance.get(kind)}
            for kind, stats in per_kind.items()} | {"all": {"reliance": reliance.get("all")}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", nargs="+", required=True, help="run directories or policy directories")
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--instructions", choices=("train", "heldout"), default="train")
    parser.add_argument("--radius", type=float, default=4.0, help="pixels around a cube centre (a cube is ~5-7 px at 64 px)")
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/attention_named.json"))
    args = parser.parse_args()
    if args.scenes < 1:
        parser.error(f"--scenes={args.scenes} must be >= 1")
    torch.set_grad_enabled(False)
    rows = []
    for path in args.checkpoint:
        directory = resolve_policy_dir(path)
        policy = CompressorVLAPolicy.from_pretrained(directory).eval()
        if not policy.config.compressor.spec.attention:
            print(f"{path}: variant {policy.config.compressor.variant} has no attention maps; skipped")
            continue
        figure = args.output.with_name(f"{args.output.stem}-{len(rows)}.png")
        args.output.parent.mkdir(parents=True, exist_ok=True)
        result = measure(policy, args.scenes, args.instructions, args.radius, figure)
        rows.append({"checkpoint": str(directory), "variant": policy.config.compressor.variant, "figure": str(figure), "maps": result})
    from crl.envs.color_cubes import PALETTE

    print(f"\n{args.scenes} scenes, {args.instructions} phrasings, mass within {args.radius} px of each cube "
          f"(chance share and top-1: {1 / len(PALETTE):.0%})")
    print(f"{'checkpoint':<50} {'map':>4} {'share':>6} {'top-1':>6} {'change':>7} {'reliance':>9}")
    for row in rows:
        for kind, r in row["maps"].items():
            cells = f"{r['share']:6.0%} {r['top1']:6.0%} {r['change']:7.3f}" if "share" in r else f"{'':>6} {'':>6} {'':>7}"
            reliance = f"{r['reliance']:9.3f}" if r.get("reliance") is not None else f"{'-':>9}"
            print(f"{row['checkpoint'][-50:]:<50} {kind:>4} {cells} {reliance}")
    write_text_atomic(args.output, json.dumps({"scenes": args.scenes, "instructions": args.instructions,
                                               "radius_px": args.radius, "rows": rows}, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
