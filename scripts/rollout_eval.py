"""Closed-loop evaluation of a checkpoint, with videos and attention maps.

    python scripts/rollout_eval.py [checkpoint=DIR] env=PickCube episodes=100 seed=S output=results.json
    python scripts/rollout_eval.py env=PickBlueCube instructions=heldout   # paraphrases never trained on
    python scripts/rollout_eval.py env=ColorSuite episodes=50              # every task of a suite, 50 each

Prints a table and writes JSON: success_rate (success at any step), success_at_end, episodes,
mean_episode_length, policy_latency_ms per chunk, actions_per_s (chunk / latency), visual_tokens,
FLOPs per chunk and the seeds. Beside the JSON: captioned episode videos (MP4, or GIF with
video_format=gif: the task's human-view camera beside the policy's own frames, with the step, the
success and the subgoals reached) and PNGs of the STC / SRC attention over camera frames, for the
task's instruction and a contrasting one. ``instructions=heldout`` gives the policy the task's held-out
paraphrases instead of its training phrasings (episodes split evenly over them); a suite reports success
per task and phrasing (``tasks`` in the JSON) and their mean.
"""

import json
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from crl.io import write_text_atomic
from crl.envs import TASKS, get_task, make_env
from crl.envs.tasks import INSTRUCTION_SETS, get_suite, is_suite
from crl.evaluation import SUCCESS_REPORTED, evaluate, evaluate_suite, format_rates, policy_env_kwargs
from crl.modules import CompressorVLAPolicy
from crl.modules.flops import count_macs
from crl.modules.vla import CONFIG_FILE
from crl.pipeline import resolve_policy_dir
from crl.run_spec import RunSpec
from crl.visualize import attention_figure, write_video


def newest_checkpoint(runs_dir: Path) -> Path:
    found = sorted(runs_dir.glob(f"**/last/policy/{CONFIG_FILE}"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise FileNotFoundError(f"no checkpoint under {runs_dir}: train one with scripts/bc.py or pass checkpoint=DIR")
    return found[-1].parent


@hydra.main(config_path="../configs", config_name="rollout_eval", version_base="1.3")
def main(cfg: DictConfig) -> None:
    if cfg.video_format not in ("mp4", "gif"):  # before any simulation
        raise ValueError(f"video_format={cfg.video_format!r}; expected 'mp4' or 'gif'")
    if cfg.checkpoint:  # a policy directory, or a run directory (its last policy)
        checkpoint = resolve_policy_dir(hydra.utils.to_absolute_path(cfg.checkpoint))
    else:
        checkpoint = newest_checkpoint(Path(hydra.utils.to_absolute_path(cfg.runs_dir)))
        print(f"[rollout_eval] newest checkpoint: {checkpoint}")
    if cfg.instructions not in INSTRUCTION_SETS:
        raise ValueError(f"instructions={cfg.instructions!r}; expected one of {list(INSTRUCTION_SETS)}")
    tasks = get_suite(cfg.env.id, cfg.env.get("tasks"))  # an unknown env, naming the known ones
    for name in tasks:
        get_task(name).phrasings(cfg.instructions)  # a task without held-out phrasings, named
    torch.manual_seed(0)
    policy = CompressorVLAPolicy.from_pretrained(checkpoint).eval()
    task = get_task(tasks[0])
    phrasings = task.phrasings(cfg.instructions)
    env_kwargs = policy_env_kwargs(policy, {k: v for k, v in OmegaConf.to_container(cfg.env, resolve=True).items()
                                            if k not in ("id", "tasks", "num_envs", "image_size", "cameras", "ignore_terminations")
                                            and v is not None})
    env = make_env(tasks[0], image_size=policy.config.vision.image_size, cameras=policy.config.cameras,
                   ignore_terminations=cfg.full_episodes, **env_kwargs)
    if env.action_spec.shape[-1] != policy.config.action_dim:
        env.close()
        raise ValueError(f"checkpoint {checkpoint} predicts {policy.config.action_dim}-D actions; "
                         f"env {tasks[0]} takes {env.action_spec.shape[-1]}-D actions")
    # null: the checkpoint's (what its run executed), else the task's (TaskSpec.replan_interval)
    given = cfg.replan_interval if cfg.replan_interval is not None else policy.config.replan_interval
    replan = RunSpec.resolve(cfg.env.id, tasks=cfg.env.get("tasks"), replan_interval=given,
                             chunk_size=policy.config.chunk_size).replan_interval
    common = dict(episodes=cfg.episodes, seed=cfg.seed, replan_interval=replan,
                  stop_on_success=not cfg.full_episodes, record=max(cfg.videos, 1))
    if cfg.env.get("instruction") is not None and (is_suite(cfg.env.id) or cfg.instructions != "train"):
        env.close()
        raise ValueError(f"env.instruction={cfg.env.instruction!r} gives every episode one instruction: leave instructions="
                         f"{cfg.instructions} and suites aside (or drop env.instruction to evaluate the task's phrasings)")
    if cfg.env.get("instruction") is None and (is_suite(cfg.env.id) or len(phrasings) > 1 or cfg.instructions != "train"):
        env.close()  # per task and phrasing, each block its own env
        env_kwargs.pop("instruction", None)
        result = evaluate_suite(policy, tasks if is_suite(cfg.env.id) else cfg.env.id, instructions=cfg.instructions, env_kwargs=env_kwargs,
                                num_envs=cfg.env.num_envs, **common)
    else:
        if cfg.env.num_envs > 1:  # several simulator processes, each with its own env
            env.close()
            env = None
        result = evaluate(policy, cfg.env.id, env=env, env_kwargs=env_kwargs, num_envs=cfg.env.num_envs, **common)
        if env is not None:
            env.close()
    macs = count_macs(policy.config, text_tokens=len(policy.model.instructions([task.instruction])[1][0]))
    chunk = policy.config.chunk_size
    report = {
        "checkpoint": str(checkpoint), "task": cfg.env.id, "instructions": cfg.instructions,
        "instruction": phrasings[0] if len(tasks) == 1 and len(phrasings) == 1 else None,
        "success_rate": result["success_rate"], "success_at_end": result["success_at_end"] if cfg.full_episodes else None,
        "success": SUCCESS_REPORTED,
        "subgoal_rates": result["subgoal_rates"],
        "episodes": result["episodes"], "mean_episode_length": result["mean_episode_length"],
        "policy_latency_ms": result["policy_latency_ms"], "actions_per_s": chunk / (result["policy_latency_ms"] / 1e3),
        "visual_tokens": policy.config.visual_tokens, "gmacs_per_chunk": macs["total"] / 1e9,
        "gflops_per_chunk": 2 * macs["total"] / 1e9, "seeds": result["seeds"],
        "replan_interval": replan, "success_per_episode": result["success_per_episode"],
    }
    if "tasks" in result:  # per task and phrasing
        report["tasks"] = result["tasks"]
    output = Path(hydra.utils.to_absolute_path(cfg.output))
    output.parent.mkdir(parents=True, exist_ok=True)
    media = output.parent / f"{output.stem}_media"
    maps = bool(policy.config.compressor.spec.attention and cfg.attention_steps)  # the variant returns attention maps
    if (cfg.videos and result["recordings"]) or maps:
        media.mkdir(exist_ok=True)  # only where a video or a map goes: videos=0 attention_steps=[] writes the JSON alone
    report["videos"] = [str(write_video(rec, rec.instruction, media / f"episode_{i}_seed{rec.seed}.{cfg.video_format}"))
                        for i, rec in enumerate(result["recordings"][: cfg.videos])]
    if maps:
        first = result["recordings"][0]
        contrast = cfg.contrast_instruction or next(t.instruction for t in TASKS.values() if t.instruction != first.instruction)
        report["attention_maps"] = []
        for step in cfg.attention_steps:
            t = min(step, first.cameras[policy.config.cameras[0]].shape[0] - 1)
            frames = {c: first.cameras[c][t] for c in policy.config.cameras}
            report["attention_maps"].append(str(attention_figure(
                policy, frames, [first.instruction, contrast], media / f"attention_step{t}.png",
                title=f"{tasks[0]}, seed {first.seed}, step {t}")))
    write_text_atomic(output, json.dumps(report, indent=2))
    width = max(len(k) for k in report)
    for key in ("checkpoint", "task", "success_rate", "success_at_end", "episodes", "mean_episode_length",
                "policy_latency_ms", "actions_per_s", "visual_tokens", "gflops_per_chunk"):
        value = report[key]
        print(f"{key:>{width}}  {value:.4g}" if isinstance(value, float) else f"{key:>{width}}  {value}")
    print(f"{'seeds':>{width}}  {report['seeds'][0]}..{report['seeds'][-1]}")
    print(f"{'subgoals':>{width}}  {format_rates(report['subgoal_rates'])}")
    for name, entry in report.get("tasks", {}).items():
        print(f"{name:>{width}}  {entry['success_rate']:.0%}  " + ", ".join(f"{text!r} {rate:.0%}" for text, rate in entry["phrasings"].items()))
    print(f"wrote {output}" + (f" and {media}/" if media.is_dir() else ""))


if __name__ == "__main__":
    main()
