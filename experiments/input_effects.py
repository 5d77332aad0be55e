"""Which proprio entries does a trained policy read? The trainer's ``state_effects`` on a demo cache's rows.

    python experiments/input_effects.py --checkpoint runs/ablation/budget-b9e46f6f/stc_src-k16-w4 [more runs ...]
        --cache data/PickRedCube-600demos-128px-s4-dfb4fbc7ae [--steps 16 40] [--rows 48]
        [--output outputs/benchmarks/input_effects.json]

For each checkpoint (a run directory, a kept ``steps/step-N`` policy or a policy directory), the rows
of the cache's demos between ``--steps`` (e.g. after the grasp, where the goal decides the motion)
are given, one entry at a time, another row's value of that proprio entry (qpos, tcp_pose,
goal_pos, ...), and the mean absolute change of the normalised action chunk is printed
(:func:`crl.training.state_effects`, the measure training logs as ``state_effect.<entry>``). ~0: the
policy ignores the entry. On the colour suite's pick tasks a seed that grasps the named cube and never
carries it to the goal reads goal_pos at 0.005, two that carry it at 0.53 and 0.58
(``benchmarks/results/input_effects-colorpick-128px-mpnet.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from crl import keys  # noqa: E402
from crl.data.dataset import load_demo_dataset  # noqa: E402
from crl.io import write_text_atomic  # noqa: E402
from crl.modules import CompressorVLAPolicy  # noqa: E402
from crl.pipeline import resolve_policy_dir  # noqa: E402
from crl.training import state_effects  # noqa: E402


def demo_rows(cache: Path, policy: CompressorVLAPolicy, steps: tuple[int, int], rows: int, demos: int, seed: int = 0):
    """``rows`` demo rows of ``cache`` whose step in their demo is in ``[steps[0], steps[1])``, with
    the policy's proprio entries and the demo's instruction, and the entries' state columns."""
    dataset = load_demo_dataset(cache, chunk_size=policy.config.chunk_size, proprio=policy.config.proprio, num_demos=demos)
    if not dataset.meta.get("state_columns"):
        raise ValueError(f"--cache {cache}: its rows carry no state layout (a cache from before per-entry proprio); rebuild it")
    inside = dataset.data[(dataset.data["step"] >= steps[0]) & (dataset.data["step"] < steps[1])]
    if inside.shape[0] < 2:
        raise ValueError(f"--steps {steps[0]} {steps[1]}: {inside.shape[0]} rows of {cache} lie there; expected two or more")
    picked = inside[torch.randperm(inside.shape[0], generator=torch.Generator().manual_seed(seed))[:rows]]
    picked.set_non_tensor(keys.INSTRUCTION_KEY, dataset.instruction)
    return picked, dataset.meta["state_columns"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", nargs="+", required=True, help="run directories, kept steps/step-N policies or policy directories")
    parser.add_argument("--cache", type=Path, required=True, help="a demo cache directory (data/<task>-<n>demos-...)")
    parser.add_argument("--steps", type=int, nargs=2, default=(16, 40), metavar=("FROM", "TO"),
                        help="the demo steps whose rows are measured (default 16 40: after the grasp of a pick)")
    parser.add_argument("--rows", type=int, default=48)
    parser.add_argument("--demos", type=int, default=80, help="the cache's first demos read (rows are drawn from them)")
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/input_effects.json"))
    args = parser.parse_args()
    if args.rows < 2 or args.demos < 1 or not 0 <= args.steps[0] < args.steps[1]:
        parser.error(f"--rows {args.rows} (>= 2), --demos {args.demos} (>= 1), --steps {args.steps} (0 <= FROM < TO) out of range")
    if not args.cache.is_dir():
        parser.error(f"--cache {args.cache} is not a directory")
    torch.set_grad_enabled(False)
    results = []
    for path in args.checkpoint:
        directory = resolve_policy_dir(path)
        policy = CompressorVLAPolicy.from_pretrained(directory).eval()
        batch, columns = demo_rows(args.cache, policy, tuple(args.steps), args.rows, args.demos)
        effects = state_effects(policy, batch, columns, rows=args.rows)
        results.append({"checkpoint": str(directory), "effects": effects})
        print(f"{str(directory)[-60:]:<60} " + "  ".join(f"{name} {value:.3f}" for name, value in effects.items()), flush=True)
    write_text_atomic(args.output, json.dumps({"cache": str(args.cache), "steps": list(args.steps), "rows": args.rows,
                                               "results": results}, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
