"""Can the policy learn to follow the instruction at all? Behaviour cloning on the colour suite's first frames only.

    python experiments/grounding_probe.py [--steps 1500] [--first-steps 1] [--set compressor=none ...]
        [--scenes 40] [--measure-every N] [--output outputs/benchmarks/grounding_probe.json]
    python experiments/grounding_probe.py --checkpoint runs/bc/<run> [--set data.num_demos=2400]   # measure a trained policy

In a whole demo the instruction matters only until the arm's heading shows which cube it is going to
(a few frames of ~8), so a policy trained on whole demos can fit most rows while ignoring it (the suite's
policies so far: top-1 at chance). This takes that escape away: it trains on the rows of the first
``--first-steps`` demo steps only (step 0: the robot at rest, the same four cubes under each of the four
pick instructions; the label, the expert's first chunk, heads for the named cube), from the four pick
caches of ``python scripts/bc.py env=ColorSuite 'env.tasks=[PickRedCube,PickGreenCube,PickBlueCube,PickYellowCube]'``
(built here if missing). Each row's instruction is the only thing that tells the four rows of one scene
apart. Then ``benchmarks/instruction_following.py``'s measure on the demos' own scenes (fitting) and on
held-out ones (generalising), and the training loss with the true instruction against another pick
instruction on the same rows (equal: the instruction is ignored).

``--measure-every N`` keeps the policy of every N-th step (``train.keep_every``) and measures each, so one
run gives the curve (does following on new scenes rise with steps, or do the demo scenes get memorised?).

Any policy setting goes through ``--set`` (Hydra overrides of ``configs/bc.yaml``), so architectures can
be compared on the same rows and steps: e.g. ``--set compressor=none``, ``--set
model.text_encoder.pretrained=all-minilm-l6-v2``. Writes JSON, one row per invocation appended.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # benchmarks/instruction_following.py

import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402

from crl import keys  # noqa: E402
from crl.data.dataset import DemoDataset  # noqa: E402
from crl.io import write_text_atomic  # noqa: E402
from crl.modules import CompressorVLAPolicy  # noqa: E402
from crl.modules.factory import policy_from_config  # noqa: E402
from crl.pipeline import batch_augment, check_config, curriculum_config, load_demos, resolve_policy_dir, train_config  # noqa: E402
from crl.training import KeepPolicy, behaviour_cloning_trainer  # noqa: E402
from instruction_following import PICK_TASKS, measure_policy  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def first_rows(dataset: DemoDataset, first_steps: int) -> DemoDataset:
    """The rows of each demo's first ``first_steps`` steps (the frames there: stride permitting)."""
    rows = dataset.data[dataset.data["step"] < first_steps]
    if rows.shape[0] == 0:
        raise ValueError(f"--first-steps={first_steps} keeps no row (frames are rendered every data.frame_stride steps from step 0)")
    return dataclasses.replace(dataset, data=rows)


def other_task_phrasing(index: int, num_instructions: int) -> int:
    """The same phrasing of the next pick task: the suite lists each task's phrasings together, in task order."""
    per_task = num_instructions // len(PICK_TASKS)
    if per_task * len(PICK_TASKS) != num_instructions:
        raise ValueError(f"{num_instructions} instructions do not split evenly over the {len(PICK_TASKS)} pick tasks")
    return (index + per_task) % num_instructions


@torch.no_grad()
def instruction_loss(policy, dataset: DemoDataset, batch_size: int = 256) -> dict:
    """The L1 loss (normalised chunks) of every row under its own instruction, and under the next pick
    instruction in turn (same frame and state): the gap is what the instruction is worth to the policy
    (in eval mode)."""
    names = dataset.instructions
    totals = {"own": 0.0, "other": 0.0}
    for start in range(0, dataset.data.shape[0], batch_size):
        batch = dataset.data[start : start + batch_size]
        target = policy.model.normalise_actions(batch[keys.ACTION_CHUNK_KEY])
        valid = (~batch["action_is_pad"]).unsqueeze(-1).float()
        images = {cam: batch["observation", "image", cam] for cam in policy.config.cameras}
        own = batch[keys.INSTRUCTION_ID_KEY].tolist()
        for which, ids in (("own", own), ("other", [other_task_phrasing(i, len(names)) for i in own])):
            pred = policy.model(images, batch[keys.STATE_KEY], [names[i] for i in ids])
            per_row = ((pred - target).abs() * valid).mean(-1).sum(-1) / valid[..., 0].sum(-1).clamp_min(1)  # as ChunkBCLoss: unpadded steps
            totals[which] += float(per_row.sum())
    return {k: v / dataset.data.shape[0] for k, v in totals.items()}


@torch.no_grad()
def measure_scenes(policy, scenes: int) -> dict:
    """Instruction following on the demos' own scenes (fitting) and on held-out ones (generalising)."""
    return {"demo_scenes": measure_policy(policy, scenes, "train", seed_base=0),
            "held_out_scenes": measure_policy(policy, scenes, "train")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--first-steps", type=int, default=1, help="train on the rows of each demo's first N steps")
    parser.add_argument("--set", nargs="*", default=[], help="Hydra overrides of configs/bc.yaml (e.g. compressor=none)")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="measure this trained policy (a run or policy directory) on the first frames instead of training one")
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--measure-every", type=int, default=None,
                        help="also measure the policy of every N-th step (a curve; the last step is the main row)")
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/grounding_probe.json"))
    args = parser.parse_args()
    if args.steps < 1 or args.first_steps < 1 or args.scenes < 1:
        parser.error("--steps, --first-steps and --scenes must be >= 1")
    if args.measure_every is not None and not 1 <= args.measure_every < args.steps:
        parser.error(f"--measure-every={args.measure_every} must be in [1, --steps={args.steps})")
    if args.measure_every is not None and args.checkpoint is not None:
        parser.error("--measure-every measures a training run's kept steps; --checkpoint trains none")
    overrides = ["env=ColorSuite", f"env.tasks=[{','.join(PICK_TASKS)}]", "train.eval_episodes=0", "logger.backend=csv",
                 f"train.steps={args.steps}", *args.set]
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose("bc", overrides=overrides)
    check_config(cfg, script="bc.py")
    torch.manual_seed(cfg.seed)
    started = time.perf_counter()
    spec, dataset = load_demos(cfg)
    rows = first_rows(dataset, args.first_steps)
    data_s = time.perf_counter() - started
    if args.checkpoint is not None:  # a trained policy: measured, not trained
        policy, losses, train_s = CompressorVLAPolicy.from_pretrained(resolve_policy_dir(args.checkpoint)), [], 0.0
        curve, loss_curve = [], []
    else:
        policy = policy_from_config(cfg.model, cfg.compressor, action_dim=rows.data[keys.ACTION_CHUNK_KEY].shape[-1],
                                    proprio_dim=rows.data[keys.STATE_KEY].shape[-1], cameras=list(spec.cameras),
                                    camera_views=spec.camera_views, proprio=rows.meta.get("proprio"))
        with tempfile.TemporaryDirectory(prefix="grounding-probe-") as run_dir:
            train_cfg = dataclasses.replace(train_config(cfg), checkpoint_every=args.steps + 1, keep_every=args.measure_every)
            trainer = behaviour_cloning_trainer(policy, rows, train_cfg, run_dir=run_dir, task=cfg.env.id, tasks=PICK_TASKS,
                                                seed=cfg.seed, curriculum=curriculum_config(cfg), augment=batch_augment(cfg))
            tick = time.perf_counter()
            trainer.run()
            train_s = time.perf_counter() - tick
            policy = trainer.evaluation_policy()  # the moving average where --set train.ema_decay gives one, as the kept steps
            kept = range(args.measure_every, args.steps, args.measure_every) if args.measure_every else []
            curve = [{"step": step, **measure_scenes(CompressorVLAPolicy.from_pretrained(KeepPolicy.directory(trainer.run_dir, step)).eval(), args.scenes)}
                     for step in kept]
        loss_curve = [[r["step"], r["loss_bc"]] for r in trainer.history if "loss_bc" in r]  # every train.log_every steps
        losses = [loss for _, loss in loss_curve]
    torch.set_grad_enabled(False)
    policy = policy.eval()
    gap = instruction_loss(policy, rows)
    scenes = measure_scenes(policy, args.scenes)
    seen, held_out = scenes["demo_scenes"], scenes["held_out_scenes"]
    row = {"checkpoint": str(args.checkpoint) if args.checkpoint else None, "overrides": args.set,
           "variant": policy.config.compressor.variant, "steps": None if args.checkpoint else args.steps, "first_steps": args.first_steps,
           "rows": rows.data.shape[0], "loss_first_last": [losses[0], losses[-1]] if losses else None,
           "loss_own_instruction": gap["own"], "loss_other_instruction": gap["other"],
           "demo_scenes": seen, "held_out_scenes": held_out, "curve": curve, "loss_curve": loss_curve, "wall_s": {"data": data_s, "train": train_s}}
    trained = (f"the policy {args.checkpoint}" if args.checkpoint else f"loss {losses[0]:.3f} -> {losses[-1]:.3f}" if losses
               else f"no loss logged (fewer steps than train.log_every={cfg.train.log_every})")
    print(f"\n{row['rows']} rows (the first {args.first_steps} step(s) of each demo; {len(dataset.seeds)} scenes), "
          f"{'measured' if args.checkpoint else f'{args.steps} steps'}, {' '.join(args.set) or 'defaults'}: {trained}")
    print(f"loss with its own instruction {gap['own']:.3f}, with another pick instruction {gap['other']:.3f}")
    print(f"top-1 (chance 25%): demo scenes {seen['top1']:.0%} (change {seen['change']:.3f}), "
          f"held-out scenes {held_out['top1']:.0%} (change {held_out['change']:.3f}); train {train_s / 60:.1f} min")
    for point in curve:
        print(f"  step {point['step']}: top-1 demo scenes {point['demo_scenes']['top1']:.0%}, held-out {point['held_out_scenes']['top1']:.0%}")
    previous = json.loads(args.output.read_text())["rows"] if args.output.is_file() else []
    write_text_atomic(args.output, json.dumps({"rows": [*previous, row]}, indent=2))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
