"""Closed-loop evaluation of a checkpoint, with videos and attention maps.

    python scripts/rollout_eval.py [checkpoint=DIR] env=PickCube episodes=100 seed=S output=results.json

Prints a table and writes JSON: success_rate (success at any step), success_at_end, episodes,
mean_episode_length, policy_latency_ms per chunk, actions_per_s (chunk / latency), visual_tokens,
FLOPs per chunk and the seeds. Beside the JSON: captioned episode videos (MP4, or GIF with
video_format=gif: the task's human-view camera beside the policy's own frames, with the step, the
success and the subgoals reached) and PNGs of the STC / SRC attention over camera frames, for the
task's instruction and a contrasting one.
"""

import json
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from crl.io import write_text_atomic
from crl.envs import TASKS, get_task, make_env
from crl.evaluation import SUCCESS_REPORTED, evaluate, format_rates, policy_env_kwargs
from crl.modules import CompressorVLAPolicy
from crl.modules.flops import count_macs
from crl.modules.vla import CONFIG_FILE
from crl.pipeline import resolve_policy_dir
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
    torch.manual_seed(0)
    policy = CompressorVLAPolicy.from_pretrained(checkpoint).eval()
    task = get_task(cfg.env.id)
    env_kwargs = policy_env_kwargs(policy, {k: v for k, v in OmegaConf.to_container(cfg.env, resolve=True).items()
                                            if k not in ("id", "num_envs", "image_size", "cameras", "ignore_terminations")
                                            and v is not None})
    env = make_env(cfg.env.id, image_size=policy.config.vision.image_size, cameras=policy.config.cameras,
                   ignore_terminations=cfg.full_episodes, **env_kwargs)
    if env.action_spec.shape[-1] != policy.config.action_dim:
        env.close()
        raise ValueError(f"checkpoint {checkpoint} predicts {policy.config.action_dim}-D actions; "
                         f"env {cfg.env.id} takes {env.action_spec.shape[-1]}-D actions")
    if cfg.env.num_envs > 1:  # several simulator processes, each with its own env
        env.close()
        env = None
    result = evaluate(policy, cfg.env.id, episodes=cfg.episodes, seed=cfg.seed, replan_interval=cfg.replan_interval,
                      stop_on_success=not cfg.full_episodes, env=env, env_kwargs=env_kwargs, record=max(cfg.videos, 1),
                      num_envs=cfg.env.num_envs)
    if env is not None:
        env.close()
    macs = count_macs(policy.config, text_tokens=len(policy.model.instructions([task.instruction])[1][0]))
    chunk = policy.config.chunk_size
    report = {
        "checkpoint": str(checkpoint), "task": cfg.env.id, "instruction": task.instruction,
        "success_rate": result["success_rate"], "success_at_end": result["success_at_end"] if cfg.full_episodes else None,
        "success": SUCCESS_REPORTED,
        "subgoal_rates": result["subgoal_rates"],
        "episodes": result["episodes"], "mean_episode_length": result["mean_episode_length"],
        "policy_latency_ms": result["policy_latency_ms"], "actions_per_s": chunk / (result["policy_latency_ms"] / 1e3),
        "visual_tokens": policy.config.visual_tokens, "gmacs_per_chunk": macs["total"] / 1e9,
        "gflops_per_chunk": 2 * macs["total"] / 1e9, "seeds": result["seeds"],
        "replan_interval": cfg.replan_interval, "success_per_episode": result["success_per_episode"],
    }
    output = Path(hydra.utils.to_absolute_path(cfg.output))
    output.parent.mkdir(parents=True, exist_ok=True)
    media = output.parent / f"{output.stem}_media"
    media.mkdir(exist_ok=True)
    report["videos"] = [str(write_video(rec, task.instruction, media / f"episode_{i}_seed{rec.seed}.{cfg.video_format}"))
                        for i, rec in enumerate(result["recordings"][: cfg.videos])]
    if policy.config.compressor.variant != "none":
        contrast = cfg.contrast_instruction or next(t.instruction for n, t in TASKS.items() if n != cfg.env.id)
        first = result["recordings"][0].cameras
        report["attention_maps"] = []
        for step in cfg.attention_steps:
            t = min(step, first[policy.config.cameras[0]].shape[0] - 1)
            frames = {c: first[c][t] for c in policy.config.cameras}
            report["attention_maps"].append(str(attention_figure(
                policy, frames, [task.instruction, contrast], media / f"attention_step{t}.png",
                title=f"{cfg.env.id}, seed {result['seeds'][0]}, step {t}")))
    write_text_atomic(output, json.dumps(report, indent=2))
    width = max(len(k) for k in report)
    for key in ("checkpoint", "task", "success_rate", "success_at_end", "episodes", "mean_episode_length",
                "policy_latency_ms", "actions_per_s", "visual_tokens", "gflops_per_chunk"):
        value = report[key]
        print(f"{key:>{width}}  {value:.4g}" if isinstance(value, float) else f"{key:>{width}}  {value}")
    print(f"{'seeds':>{width}}  {report['seeds'][0]}..{report['seeds'][-1]}")
    print(f"{'subgoals':>{width}}  {format_rates(report['subgoal_rates'])}")
    print(f"wrote {output} and {media}/")


if __name__ == "__main__":
    main()
