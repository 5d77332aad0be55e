"""Where a behaviour-cloning training step's time goes, against what this machine's matmuls can do.

One training step of the default model at the default batch (configs/bc.yaml, configs/model/cpu.yaml),
through the real loop (:func:`crl.training.behaviour_cloning_trainer` on a real demo cache), split into
sampling, row preparation (instruction text, random shift), the forward pass of each part (vision tower,
compressor, projector, LLM, head; "forward, other": tokenising, embedding, masks, the loss), backward,
the callbacks between backward and the optimizer (the diagnostics of a log step) and the optimizer step.
Each part's FLOPs are counted in the same run (``torch.utils.flop_counter``: the project's MAC counter's
engine, forward and backward), and the **roofline** is measured here too: the best rate of a dense
``torch.matmul`` on this machine (square fp32 matrices), and the rate of a matmul at the LLM's own shape
(rows = batch x sequence, width x width), which is what small kernels can reach. Per part: achieved
GFLOP/s and time / roofline time.

Also the closed-loop evaluation's cost per episode (random weights: episodes run to the task's limit)
and the demo pipeline's cost per demo (the cache's own stage timings; benchmarks/bc_budget.py fits
start-up + per-demo cost over two sizes).

    python benchmarks/train_step.py [--task PickCube] [--steps 40] [--demos 8] [--eval-episodes 2]
                                    [--output benchmarks/results/train_step-PickCube.json]

Writes the JSON, a markdown table (``.md``) and a bar chart of time per part (``.png``) beside it.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from crl import keys  # noqa: E402
from crl.data.dataset import META_FILE, DemoDatasetSpec, build_demo_dataset, load_demo_dataset  # noqa: E402
from crl.envs import get_task  # noqa: E402
from crl.evaluation import EVAL_SEED_BASE, evaluate  # noqa: E402
from crl.io import save_figure, with_extension, write_text_atomic  # noqa: E402
from crl.modules.factory import CONFIG_DIR, load_config_group, policy_from_config  # noqa: E402
from crl.training import TrainConfig, behaviour_cloning_trainer  # noqa: E402

#: the policy's parts, timed by forward hooks (attribute of CompressorVLA -> row name)
PARTS = {"vision_tower": "vision tower", "compressor": "compressor", "multi_modal_projector": "projector",
         "proprio_projector": "proprio projector", "text_encoder": "text encoder", "language_model": "LLM", "action_head": "head"}
ROWS = ["sample", "prepare", *PARTS.values(), "forward, other", "backward", "callbacks", "optimizer"]


class PartTimer:
    """Forward hooks on the policy's parts adding each call's wall time to ``seconds[name]``."""

    def __init__(self, model: torch.nn.Module):
        self.seconds: dict[str, float] = defaultdict(float)
        self._start: dict[str, float] = {}
        self.handles = []
        for attr, name in PARTS.items():
            module = getattr(model, attr, None)
            if isinstance(module, torch.nn.Module):
                self.handles.append(module.register_forward_pre_hook(lambda *_, n=name: self._start.__setitem__(n, time.perf_counter())))
                self.handles.append(module.register_forward_hook(lambda *_, n=name: self._add(n)))

    def _add(self, name: str) -> None:
        self.seconds[name] += time.perf_counter() - self._start.pop(name)

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()


def timed_step(trainer) -> dict[str, float]:
    """:meth:`Trainer.train_step`, stage by stage (the same calls in the same order), timed."""
    clock, out = time.perf_counter, {}
    t = clock()
    batch = trainer.sampler.sample()
    out["sample"] = clock() - t
    t = clock()
    batch = trainer.prepare(batch, trainer)
    out["prepare"] = clock() - t
    t = clock()
    total = sum(value for loss in trainer.step_losses for name, value in loss(batch).items() if name.startswith("loss_"))
    out["forward"] = clock() - t
    t = clock()
    trainer.updater.backward(total)
    out["backward"] = clock() - t
    t = clock()
    for callback in trainer.callbacks:
        callback.after_backward(trainer, batch)
    out["callbacks"] = clock() - t
    t = clock()
    trainer.updater.apply()
    out["optimizer"] = clock() - t
    trainer.step += 1
    return out


def counted_flops(trainer) -> tuple[dict[str, float], float, float]:
    """FLOPs of one step's forward per part, and of the whole forward and backward: the model called
    on a prepared batch as the policy calls it, and the chunk L1 loss (FlopCounterMode's module
    tracker needs plain modules, not the TensorDict wrappers)."""
    model = trainer.policy.model
    batch = trainer.prepare(trainer.sampler.sample(), trainer)
    images = {c: batch.get((*keys.IMAGE_KEY, c)) for c in model.config.cameras}
    state = batch.get(keys.STATE_KEY) if model.config.proprio_dim else None
    instructions = list(batch.get(keys.INSTRUCTION_KEY).tolist() if hasattr(batch.get(keys.INSTRUCTION_KEY), "tolist")
                        else batch.get(keys.INSTRUCTION_KEY))
    target = model.normalise_actions(batch.get(keys.ACTION_CHUNK_KEY))
    with FlopCounterMode(display=False) as forward_counter:
        loss = (model(images, state, instructions) - target).abs().mean()
    with FlopCounterMode(display=False) as backward_counter:
        loss.backward()
    trainer.updater.optimizer.zero_grad(set_to_none=True)
    per_part = defaultdict(float)
    for module, counts in forward_counter.get_flop_counts().items():
        parts = module.split(".")
        if len(parts) == 2 and parts[-1] in PARTS:  # CompressorVLA.<part>: everything under it
            per_part[PARTS[parts[-1]]] += sum(counts.values())
    return dict(per_part), float(forward_counter.get_total_flops()), float(backward_counter.get_total_flops())


def matmul_rate(m: int, k: int, n: int, seconds: float = 0.5) -> float:
    """Sustained FLOP/s of ``(m, k) @ (k, n)`` in fp32 (after a warm-up), over about ``seconds``."""
    a, b = torch.randn(m, k), torch.randn(k, n)
    for _ in range(3):
        a @ b
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        a @ b
        calls += 1
    return 2.0 * m * k * n * calls / elapsed


def plot(rows: list[dict], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    names = [r["part"] for r in rows]
    ax.barh(names, [r["ms"] for r in rows], color="tab:blue", label="measured")
    ax.barh(names, [r["roofline_ms"] or 0.0 for r in rows], color="tab:orange", alpha=0.8, height=0.4, label="roofline (peak matmul)")
    ax.invert_yaxis()
    ax.set_xlabel("ms per training step")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="lower right")
    fig.tight_layout()
    return save_figure(fig, path)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="PickCube")
    parser.add_argument("--steps", type=int, default=40, help="timed steps (after 5 of warm-up); a log step's diagnostics are apart")
    parser.add_argument("--demos", type=int, default=8, help="demos in the cache trained on (sampling cost does not depend on it)")
    parser.add_argument("--data-dir", type=Path, default=None, help="a demo cache root to reuse (default: a temporary one)")
    parser.add_argument("--frame-stride", type=int, default=None, help="the demos' frame stride (default: configs/bc.yaml's)")
    parser.add_argument("--loop-steps", type=int, default=None,
                        help="steps of the loop as it runs, log steps included (default: train.log_every, one log step)")
    parser.add_argument("--eval-episodes", type=int, default=2)
    parser.add_argument("--compressor", default="stc_src")
    parser.add_argument("--no-fused", dest="fused", action="store_false", help="the per-tensor AdamW loop, not the fused kernel")
    parser.add_argument("--output", type=Path, default=Path("outputs/benchmarks/train_step.json"))
    args = parser.parse_args(argv)
    if args.steps < 1 or args.demos < 1 or args.eval_episodes < 0 or (args.loop_steps is not None and args.loop_steps < 1):
        raise ValueError(f"--steps {args.steps}, --demos {args.demos}, --loop-steps {args.loop_steps}: expected >= 1; "
                         f"--eval-episodes {args.eval_episodes}: >= 0")
    bc = OmegaConf.load(CONFIG_DIR / "bc.yaml")
    model_cfg = load_config_group("model", "cpu")
    task = get_task(args.task)
    started = time.perf_counter()

    with tempfile.TemporaryDirectory(prefix="crl-train-step-") as tmp:
        root = args.data_dir or Path(tmp) / "data"
        spec = DemoDatasetSpec(task=args.task, num_demos=args.demos, image_size=model_cfg["vision"]["image_size"],
                               frame_stride=args.frame_stride or bc.data.frame_stride, source=task.demo_source)
        cache = build_demo_dataset(spec, root, num_procs=bc.data.num_procs)
        meta = json.loads((cache / META_FILE).read_text())
        dataset = load_demo_dataset(cache, chunk_size=model_cfg["chunk_size"], proprio=task.proprio)
        torch.manual_seed(0)
        policy = policy_from_config(model_cfg, load_config_group("compressor", args.compressor),
                                    action_dim=dataset.data[keys.ACTION_CHUNK_KEY].shape[-1],
                                    proprio_dim=dataset.data[keys.STATE_KEY].shape[-1], proprio=dataset.meta.get("proprio"))
        cfg = TrainConfig(steps=10**6, batch_size=bc.optim.batch_size, lr=bc.optim.lr, random_shift=bc.train.random_shift,
                          log_every=bc.train.log_every, warmup_steps=bc.train.warmup_steps, fused=args.fused)
        trainer = behaviour_cloning_trainer(policy, dataset, cfg, run_dir=Path(tmp) / "run", task=args.task,
                                            curriculum=None)
        trainer.train_mode()

        # the loop as it runs (log steps' diagnostics included at their share): steps/s
        for _ in range(5):
            trainer.train_step()
        trainer.step = 1  # not a log step next: the diagnostics' share is counted below, apart
        loop_steps = args.loop_steps or cfg.log_every
        start = time.perf_counter()
        for _ in range(loop_steps):
            trainer.train_step()
        loop_s = (time.perf_counter() - start) / loop_steps

        # the same steps stage by stage, away from a log step; then one log step's callbacks
        timer = PartTimer(policy.model)
        stages = defaultdict(float)
        trainer.step = 1
        for _ in range(args.steps):
            for name, seconds in timed_step(trainer).items():
                stages[name] += seconds / args.steps
        parts = {name: seconds / args.steps for name, seconds in timer.seconds.items()}
        timer.remove()
        trainer.step = cfg.log_every - 1  # the next step logs: the diagnostics run between backward and the optimizer
        log_step = timed_step(trainer)
        flops, forward_flops, backward_flops = counted_flops(trainer)

        # this machine's matmul rates: the peak (square) and at the LLM's own shape
        peak = max(matmul_rate(n, n, n) for n in (512, 1024, 2048))
        width = model_cfg["llm"]["hidden_size"]
        tokens = policy.model.config.visual_tokens + 1 + (dataset.data[keys.STATE_KEY].shape[-1] > 0) + 20 \
            + policy.model.config.chunk_size * policy.model.config.action_dim
        at_llm_shape = matmul_rate(bc.optim.batch_size * tokens, width, width)

        eval_result = None
        if args.eval_episodes:
            t = time.perf_counter()
            policy.eval()
            eval_result = evaluate(policy, args.task, episodes=args.eval_episodes, seed=EVAL_SEED_BASE, stop_on_success=True,
                                   exclude_seeds=dataset.seeds, progress=False)
            eval_s = time.perf_counter() - t

    rows = [{"part": "sample", "seconds": stages["sample"], "flops": 0.0},
            {"part": "prepare", "seconds": stages["prepare"], "flops": 0.0}]
    for name in PARTS.values():
        if name in parts:
            rows.append({"part": name, "seconds": parts[name], "flops": flops.get(name, 0.0)})
    rows.append({"part": "forward, other", "seconds": stages["forward"] - sum(parts.values()),
                 "flops": forward_flops - sum(flops.values())})
    rows += [{"part": "backward", "seconds": stages["backward"], "flops": backward_flops},
             {"part": "callbacks", "seconds": stages["callbacks"], "flops": 0.0},
             {"part": "optimizer", "seconds": stages["optimizer"], "flops": 0.0}]
    for row in rows:
        row["ms"] = 1000 * row["seconds"]
        row["gflops_per_s"] = row["flops"] / row["seconds"] / 1e9 if row["flops"] and row["seconds"] > 0 else None
        row["roofline_ms"] = 1000 * row["flops"] / peak if row["flops"] else None
        row["time_over_roofline"] = row["seconds"] / (row["flops"] / peak) if row["flops"] else None
    step_s = sum(r["seconds"] for r in rows)
    step_flops = forward_flops + backward_flops
    result = {
        "task": args.task, "compressor": args.compressor, "batch_size": bc.optim.batch_size, "image_size": model_cfg["vision"]["image_size"],
        "steps": args.steps, "threads": torch.get_num_threads(), "interop_threads": torch.get_num_interop_threads(),
        "fused_adamw": trainer.updater.fused,
        "torch": torch.__version__, "machine": platform.processor() or platform.machine(),
        "parts": rows,
        "step_s": step_s, "loop_step_s": loop_s, "loop_steps_per_s": 1 / loop_s,
        "log_step_callbacks_s": log_step["callbacks"], "log_every": cfg.log_every,
        "step_gflop": step_flops / 1e9, "forward_gflop": forward_flops / 1e9, "backward_gflop": backward_flops / 1e9,
        "roofline": {"peak_gflops_per_s": peak / 1e9, "at_llm_shape_gflops_per_s": at_llm_shape / 1e9,
                     "llm_shape": [bc.optim.batch_size * tokens, width, width],
                     "step_roofline_s": step_flops / peak, "step_over_roofline": step_s / (step_flops / peak)},
        "demos": {"count": meta.get("num_demos", args.demos), "source": spec.source, "timings_s": meta.get("timings", {}),
                  "s_per_demo": sum(meta.get("timings", {}).values()) / args.demos},
        "evaluation": None if eval_result is None else {
            "episodes": args.eval_episodes, "s_per_episode": eval_s / args.eval_episodes,
            "mean_episode_length": eval_result["mean_episode_length"], "policy_latency_ms": eval_result["policy_latency_ms"],
            "note": "random weights: episodes run to the task's limit (the worst case per episode); one process"},
        "wall_s": time.perf_counter() - started,
    }

    lines = [f"# One training step: {args.task}, batch {bc.optim.batch_size}, {args.compressor}, {torch.get_num_threads()} threads", "",
             "| part | ms | GFLOP | GFLOP/s | time / roofline |", "|---|---:|---:|---:|---:|"]
    for r in rows:
        rate = "" if r["gflops_per_s"] is None else f"{r['gflops_per_s']:.1f}"
        over = "" if r["time_over_roofline"] is None else f"{r['time_over_roofline']:.1f}x"
        lines.append(f"| {r['part']} | {r['ms']:.1f} | {r['flops'] / 1e9:.3f} | {rate} | {over} |")
    lines += [f"| **step** | **{1000 * step_s:.1f}** | **{step_flops / 1e9:.3f}** | **{step_flops / step_s / 1e9:.1f}** | "
              f"**{result['roofline']['step_over_roofline']:.1f}x** |", "",
              f"Roofline: dense fp32 matmul peak {peak / 1e9:.1f} GFLOP/s; at the LLM's shape {tuple(result['roofline']['llm_shape'])} "
              f"{at_llm_shape / 1e9:.1f} GFLOP/s. The loop as it runs: {1 / loop_s:.2f} steps/s (a log step's callbacks "
              f"{1000 * log_step['callbacks']:.0f} ms, every {cfg.log_every} steps).",
              f"Demos ({spec.source}): {result['demos']['s_per_demo']:.2f} s per demo at {args.demos} demos, start-up included."]
    if eval_result is not None:
        lines.append(f"Evaluation: {result['evaluation']['s_per_episode']:.1f} s per episode ({eval_result['mean_episode_length']:.0f} "
                     f"steps, policy {eval_result['policy_latency_ms']:.1f} ms per call), one process.")
    table = "\n".join(lines) + "\n"
    print("\n" + table)
    write_text_atomic(args.output, json.dumps(result, indent=2))
    write_text_atomic(with_extension(args.output, ".md"), table)
    plot(rows, with_extension(args.output, ".png"), f"{args.task}: {1000 * step_s:.0f} ms per step, roofline "
         f"{1000 * step_flops / peak:.1f} ms ({peak / 1e9:.0f} GFLOP/s peak matmul)")
    print(f"wrote {args.output} (+ .md, .png)")
    return result


if __name__ == "__main__":
    main()
