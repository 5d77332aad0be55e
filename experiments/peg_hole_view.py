"""How large PegInsertionSide's hole appears to a camera view: geometry over held-out scenes, and the frames.

A policy lines the peg up with a hole 3 mm wider than the peg; a view shows that only if the hole's opening
covers pixels. For each view and each scene (seeds from ``--first-seed``; the hole's pose and radius at reset,
no rendering), the opening's width across its short axis in pixels at ``--image-size``:
``2 r f / d |cos theta|`` (``f`` the focal length in pixels, ``d`` the distance to the hole's centre,
``theta`` the angle between the line of sight and the hole's axis: a hole seen edge-on has none), and whether the
hole's centre is in frame (within 0.9 of the half field of view). Occlusion by the arm is not in it: ``--frames``
renders the expert's episodes from the task's base camera and ``hole_camera`` or the last ``--view`` (rows: seeds;
columns: every 15th step and the last).

    python experiments/peg_hole_view.py --frames benchmarks/results/peg-hole-camera-frames.png
    python experiments/peg_hole_view.py --view '{"fov": 0.6, "eye": [0.3, 0.0, 0.1], "target": [0.0, 0.3, 0.08]}' \\
        --frames /tmp/candidate.png --out /tmp/candidate

Writes JSON and a markdown table (atomically).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from crl.io import with_extension, write_text_atomic  # noqa: E402

#: the views hole_camera was chosen against: the first candidate (beside the peg's path, 12 degrees down) and one
#: from higher up, nearer the hole's axis (its opening as wide, but the hand passes in front of the hole on some seeds)
REFERENCE_VIEWS = {"beside the path, 12 degrees down": {"fov": 0.6, "eye": [0.45, -0.05, 0.2], "target": [0.0, 0.3, 0.08]},
                   "higher, nearer the axis": {"fov": 0.6, "eye": [0.25, -0.15, 0.25], "target": [0.0, 0.3, 0.08]}}


def hole_poses(seeds: list[int]) -> list[tuple[torch.Tensor, torch.Tensor, float]]:
    """``(centre, axis, radius)`` of the hole at reset for each seed (state mode: physics only)."""
    from crl.envs import ManiSkillEnv

    env = ManiSkillEnv("PegInsertionSide", obs_mode="state")
    out = []
    try:
        for seed in seeds:
            env.set_seed(seed)
            env.reset()
            base = env._env.unwrapped
            pose = base.box_hole_pose
            axis = pose.to_transformation_matrix()[0, :3, 0].float()  # the hole runs along its pose's x axis
            out.append((pose.p[0].clone(), axis, float(base.box_hole_radii[0])))
    finally:
        env.close()
    return out


def opening_pixels(view: dict, holes, image_size: int) -> dict:
    """The hole's opening (short axis, px) seen from ``view`` in each scene; 0 where its centre leaves the frame."""
    eye, target = torch.tensor(view["eye"]), torch.tensor(view["target"])
    forward = (target - eye) / (target - eye).norm()
    focal = image_size / 2 / math.tan(view["fov"] / 2)
    widths, in_frame = [], 0
    for centre, axis, radius in holes:
        sight = centre - eye
        distance = float(sight.norm())
        inside = math.acos(max(-1.0, min(1.0, float(sight @ forward) / distance))) < 0.9 * view["fov"] / 2
        in_frame += inside
        widths.append(2 * radius * focal / distance * abs(float(sight @ axis)) / distance if inside else 0.0)
    px = torch.tensor(widths)
    return {"in_frame": in_frame, "median_px": float(px.median()), "p10_px": float(px.quantile(0.1)), "min_px": float(px.min())}


def demo_frames(view: dict, seeds: list[int], image_size: int, path: Path) -> None:
    """The expert's episodes on ``seeds``, base camera above the view, every 15th step and the last (a PNG)."""
    from PIL import Image

    from crl.envs import ManiSkillEnv
    from crl.envs.tasks import PEG_INSERTION_VIEW
    from crl.experts import PegInsertionSideExpert

    rows = []
    for seed in seeds:
        env = ManiSkillEnv("PegInsertionSide", image_size=image_size, cameras=["base_camera", "hole_camera"],
                           camera_views={**PEG_INSERTION_VIEW, "hole_camera": view})
        try:
            env.set_seed(seed)
            td, expert, frames = env.reset(), PegInsertionSideExpert(), []

            def both_views(td):  # the base camera above the view
                return torch.cat([td["observation", "image", c] for c in env.cameras], -2)

            for t in range(env.task.max_episode_steps):
                if t % 15 == 0:
                    frames.append(both_views(td))
                td = env.step(td.set("action", expert(env._env).reshape(-1)))["next"]
                if td["success"].item():
                    break
            frames.append(both_views(td))
        finally:
            env.close()
        rows.append(torch.cat(frames[-8:], -1))
    width = max(r.shape[-1] for r in rows)
    grid = torch.cat([torch.nn.functional.pad(r, (0, width - r.shape[-1])) for r in rows], -2)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial.png")
    Image.fromarray(grid.permute(1, 2, 0).numpy()).save(partial)
    partial.replace(path)


def markdown(result: dict) -> str:
    lines = [f"PegInsertionSide's hole opening (short axis) at {result['image_size']} px over {result['scenes']} scenes "
             f"(seeds {result['first_seed']}+, at reset; geometry, occlusion not counted).", "",
             "| view | fov | eye | target | in frame | median px | p10 px | min px |", "|---|---|---|---|---|---|---|---|"]
    for r in result["views"]:
        v = r["view"]
        lines.append(f"| {r['name']} | {v['fov']} | {v['eye']} | {v['target']} | {r['in_frame']} | {r['median_px']:.1f} | "
                     f"{r['p10_px']:.1f} | {r['min_px']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--view", action="append", default=[], help="a view as JSON {fov, eye, target}; repeatable")
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--first-seed", type=int, default=1_000_000, help="held-out seeds (demos use 0+)")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--frames", type=Path, default=None, help="also render the expert's episodes from hole_camera, or "
                        "from the last --view where given (PNG)")
    parser.add_argument("--frame-seeds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "peg_hole_view")
    args = parser.parse_args(argv)
    if args.scenes < 1 or args.image_size < 16 or args.frame_seeds < 1:
        raise ValueError(f"--scenes={args.scenes} and --frame-seeds={args.frame_seeds} must be >= 1, --image-size={args.image_size} >= 16")
    from crl.envs.tasks import PEG_HOLE_VIEW, PEG_INSERTION_VIEW, is_full_view, normalise_camera_views

    views = {"front (PEG_INSERTION_VIEW)": PEG_INSERTION_VIEW["base_camera"], **REFERENCE_VIEWS,
             "hole_camera (PEG_HOLE_VIEW)": PEG_HOLE_VIEW["hole_camera"]}
    for i, text in enumerate(args.view):
        view = json.loads(text)
        if not isinstance(view, dict) or not is_full_view(view):
            raise ValueError(f"--view {text!r} must be a JSON object with fov, eye and target")
        name = f"--view {i + 1}"
        views[name] = normalise_camera_views({name: view}, [name])[name]  # unknown fields, bad points: named there
    warnings.filterwarnings("ignore")
    seeds = list(range(args.first_seed, args.first_seed + args.scenes))
    holes = hole_poses(seeds)
    rows = [{"name": name, "view": view, **opening_pixels(view, holes, args.image_size)} for name, view in views.items()]
    result = {"image_size": args.image_size, "scenes": args.scenes, "first_seed": args.first_seed, "views": rows,
              "command": "python experiments/peg_hole_view.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    if args.frames is not None:
        demo_frames(rows[-1]["view"], seeds[: args.frame_seeds], args.image_size, args.frames)
        result["frames"] = str(args.frames)
    print(markdown(result))
    out = with_extension(args.out, ".json")
    write_text_atomic(out, json.dumps(result, indent=2))
    write_text_atomic(with_extension(out, ".md"), markdown(result))
    print(f"wrote {out} and {with_extension(out, '.md')}")
    return result


if __name__ == "__main__":
    main()
