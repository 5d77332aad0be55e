"""How exact is recolouring (``curriculum.recolour_share``)? A recoloured frame against the simulator's own.

    python experiments/recolour_fidelity.py                       # 8 held-out scenes, at reset and along the expert's episode
    python experiments/recolour_fidelity.py --scenes 20 --steps 0 10 20 30

For each scene (a colour-suite seed) and each step of the scripted expert's episode (the arm at rest,
reaching, grasping, carrying), one random permutation ``pi`` of the cube colours: the frame recoloured
by :class:`crl.data.recolour.CubeRecolour` is compared with the frame the simulator renders from the
same state with every cube of colour ``c`` moved to the pose of the cube ``pi^-1(c)`` (so the cube
of colour ``pi(c)`` lies where ``c`` lay: the scene the recoloured row claims to show). Per frame:
the cube pixels found per colour, the largest and mean gap (of 255) on the recoloured pixels and over
the whole frame, and the pixels the simulator changed that recolouring missed (a gap > 20 outside
the recoloured ones). Writes JSON and a PNG (frame | recoloured | simulator, per row), atomically.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from crl.io import save_figure, with_extension, write_text_atomic  # noqa: E402

#: a simulator pixel that moved by more than this (of 255) is a cube pixel recolouring should have found
MISSED_GAP = 20


def compare(recolour, frame, simulated, perm) -> dict:
    """Figures of one recoloured frame (3, H, W) against the simulator's (3, H, W)."""
    label = recolour.label(frame[None])[0]
    out = recolour.recolour(frame[None], perm[None])[0]
    moved = (label >= 0) & (perm[label.clamp_min(0)] != label)
    gap = (out.int() - simulated.int()).abs()
    changed = (simulated.int() - frame.int()).abs().amax(0) > MISSED_GAP
    return {"pixels": [int((label == c).sum()) for c in range(len(recolour.names))],
            "recoloured": int(moved.sum()),
            "max_gap": int(gap[:, moved].max()) if moved.any() else 0,
            "mean_gap": float(gap[:, moved].float().mean()) if moved.any() else 0.0,
            "frame_mean_gap": float(gap.float().mean()),
            "missed": int((changed & ~moved).sum()),
            "images": (frame, out, simulated)}


def measure(task: str, scenes: int, seed: int, steps: list[int]) -> list[dict]:
    import torch

    from crl import keys
    from crl.data.recolour import CubeRecolour
    from crl.envs import ManiSkillEnv, get_task
    from crl.envs.tasks import COLOR_RGBA
    from crl.experts import make_expert

    recolour = CubeRecolour(COLOR_RGBA, share=1.0)
    camera = (*keys.IMAGE_KEY, get_task(task).cameras[0])
    generator = torch.Generator().manual_seed(seed)
    env, expert = ManiSkillEnv(task, image_size=64), make_expert(get_task(task).env_id)
    rows = []
    try:
        for scene in range(seed, seed + scenes):
            td = env.reset(seed=scene)
            for step in range(max(steps) + 1):
                if step in steps:
                    perm = torch.randperm(len(recolour.names), generator=generator)
                    state = env._env.unwrapped.get_state_dict()
                    moved = {f"{recolour.names[perm[c]]}_cube": state["actors"][f"{name}_cube"]  # colour pi(c) where c was
                             for c, name in enumerate(recolour.names)}
                    simulated = env.observe_state({**state, "actors": {**state["actors"], **moved}})[camera]
                    env._env.unwrapped.set_state_dict(state)  # back to the episode's own state before the expert steps on
                    rows.append({"seed": scene, "step": step, "perm": [recolour.names[i] for i in perm.tolist()],
                                 **compare(recolour, td[camera], simulated, perm)})
                td = env.step(td.set(keys.ACTION_KEY, expert(env._env).float()))["next"]
    finally:
        env.close()
    return rows


def plot_rows(rows: list[dict], path: Path) -> None:
    """Each row's frame, recoloured frame and simulator frame side by side, written by :func:`crl.io.save_figure`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 3, figsize=(6, 2 * len(rows)), squeeze=False)
    for ax_row, row in zip(axes, rows):
        for ax, image, title in zip(ax_row, row["images"], ("frame", "recoloured", "simulator")):
            ax.imshow(image.permute(1, 2, 0).numpy())
            ax.set_xticks([]), ax.set_yticks([])
            ax.set_title(f"{title}" + (f" (seed {row['seed']}, step {row['step']})" if title == "frame" else ""), fontsize=6)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="PickRedCube", help="a colour-suite task (its scenes; the expert drives the arm)")
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--seed", type=int, default=1_000_000, help="the first scene's seed (held out from the demos' 0 up)")
    parser.add_argument("--steps", type=int, nargs="+", default=[0, 10, 20], help="expert steps at which a frame is compared")
    parser.add_argument("--figure-rows", type=int, default=6, help="rows of the PNG (0: none)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "recolour_fidelity")
    args = parser.parse_args(argv)
    from crl.envs.tasks import color_tasks

    if args.task not in color_tasks():
        raise ValueError(f"--task={args.task}: expected a colour-suite task, one of {list(color_tasks())}")
    if args.scenes < 1 or min(args.steps) < 0:
        raise ValueError(f"--scenes={args.scenes} must be >= 1 and --steps={args.steps} >= 0")
    rows = measure(args.task, args.scenes, args.seed, sorted(set(args.steps)))
    summary = {"frames": len(rows), "max_gap": max(r["max_gap"] for r in rows),
               "mean_gap": sum(r["mean_gap"] * r["recoloured"] for r in rows) / max(1, sum(r["recoloured"] for r in rows)),
               "frame_mean_gap": sum(r["frame_mean_gap"] for r in rows) / len(rows), "missed": sum(r["missed"] for r in rows),
               "cube_pixels_min": min(min(r["pixels"]) for r in rows)}
    for row in rows:
        print(f"seed {row['seed']} step {row['step']:>2}: pixels {row['pixels']}, recoloured {row['recoloured']}, "
              f"gap max {row['max_gap']} mean {row['mean_gap']:.2f}, frame {row['frame_mean_gap']:.3f}, missed {row['missed']}")
    print(f"{summary['frames']} frames: largest gap {summary['max_gap']} of 255, mean {summary['mean_gap']:.2f} on recoloured "
          f"pixels, {summary['frame_mean_gap']:.3f} over the frame; {summary['missed']} changed pixels missed")
    result = {"command": " ".join(["python", "experiments/recolour_fidelity.py", *(argv if argv is not None else sys.argv[1:])]),
              "task": args.task, "seeds": [args.seed, args.seed + args.scenes - 1], "steps": sorted(set(args.steps)),
              "summary": summary, "rows": [{k: v for k, v in r.items() if k != "images"} for r in rows]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(with_extension(args.out, ".json"), json.dumps(result, indent=1))
    if args.figure_rows:
        plot_rows(rows[: args.figure_rows], with_extension(args.out, ".png"))
    return result


if __name__ == "__main__":
    main()
