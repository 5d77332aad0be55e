"""Behaviour cloning end to end: demos -> Compressor-VLA policy -> closed-loop success rate.

    python scripts/bc.py env=PickCube [compressor=none] [seed=1] [checkpoint_dir=DIR] [+experiment=smoke]

Generates (or reuses) the demo cache, trains with AdamW on the paper's schedule shape, evaluates
in closed loop every train.eval_every steps on seeds the demos did not use, logs to wandb
(offline) and CSV, draws the training curve, checkpoints atomically, resumes from the last
checkpoint of checkpoint_dir, and ends with the success rate over eval.episodes episodes.
"""

import json
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from crl.io import write_text_atomic
from crl import keys
from crl.data.dataset import DemoDatasetSpec, build_demo_dataset, load_demo_dataset
from crl.envs import get_task
from crl.modules.factory import policy_from_config
from crl.evaluation import evaluate, format_rates
from crl.loggers import make_logger
from crl.trainer import BCTrainer, TrainConfig, plot_history, write_history_csv


@hydra.main(config_path="../configs", config_name="bc", version_base="1.3")
def main(cfg: DictConfig) -> None:
    started = time.perf_counter()
    run_dir = Path(hydra.utils.to_absolute_path(cfg.checkpoint_dir))
    task = get_task(cfg.env.id)  # an unknown env fails here, naming the known ones
    train_cfg = TrainConfig(**OmegaConf.to_container(cfg.train), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay,
                            batch_size=cfg.optim.batch_size, grad_clip=cfg.optim.grad_clip)
    torch.manual_seed(cfg.seed)

    spec = DemoDatasetSpec(
        task=cfg.env.id, num_demos=cfg.data.num_demos, image_size=cfg.env.image_size, frame_stride=cfg.data.frame_stride,
        control_mode=cfg.env.control_mode, cameras=cfg.env.cameras, robot_uids=cfg.env.robot_uids,
        camera_views=OmegaConf.to_container(cfg.env.camera_views) if cfg.env.camera_views is not None else None,
        demo_path=hydra.utils.to_absolute_path(cfg.data.demo_path) if cfg.data.demo_path else None,
        source=cfg.data.source,
    )
    cache = build_demo_dataset(spec, hydra.utils.to_absolute_path(cfg.data.dir), num_procs=cfg.data.num_procs)
    proprio = list(cfg.env.proprio) if cfg.env.get("proprio") is not None else task.proprio
    dataset = load_demo_dataset(cache, chunk_size=cfg.model.chunk_size, proprio=proprio, num_demos=spec.num_demos)
    data_done = time.perf_counter()

    policy = policy_from_config(
        cfg.model, cfg.compressor, action_dim=dataset.data[keys.ACTION_CHUNK_KEY].shape[-1],
        proprio_dim=dataset.data[keys.STATE_KEY].shape[-1], cameras=list(spec.cameras), camera_views=spec.camera_views,
        proprio=dataset.meta.get("proprio"),
    )
    logger = make_logger(cfg.logger.backend, run_dir, exp_name=run_dir.name, project=cfg.logger.project)
    # evaluation envs see what the demos saw: the same control mode and robot (cameras and their views
    # come from the policy's config)
    env_kwargs = {"control_mode": spec.control_mode, "robot_uids": spec.robot_uids}
    trainer = BCTrainer(policy, dataset, train_cfg, run_dir=run_dir, task=cfg.env.id, seed=cfg.seed, logger=logger,
                        env_kwargs=env_kwargs, eval_processes=cfg.eval.num_envs)
    trainer.maybe_resume()
    trainer.run()
    train_done = time.perf_counter()

    final = evaluate(policy, cfg.env.id, episodes=cfg.eval.episodes, seed=cfg.eval.seed,
                     replan_interval=cfg.train.replan_interval, exclude_seeds=dataset.seeds,
                     stop_on_success=not cfg.eval.full_episodes, env_kwargs=env_kwargs, num_envs=cfg.eval.num_envs)
    write_history_csv(trainer.history, run_dir / "history.csv")
    plot_history(trainer.history, run_dir / "training_curve.png")
    results = {
        "task": cfg.env.id, "instruction": task.instruction, "compressor": cfg.compressor.variant,
        "visual_tokens": policy.config.visual_tokens, "success_rate": final["success_rate"],
        "success_at_end": final["success_at_end"] if cfg.eval.full_episodes else None, "episodes": final["episodes"],
        "subgoal_rates": final["subgoal_rates"],
        "mean_episode_length": final["mean_episode_length"], "policy_latency_ms": final["policy_latency_ms"],
        "eval_seeds": [final["seeds"][0], final["seeds"][-1]], "num_demos": len(dataset.seeds), "data_source": spec.source,
        "train_frames": dataset.data.shape[0], "steps": trainer.step,
        "wall_s": {"data": data_done - started, "train": train_done - data_done, "eval": time.perf_counter() - train_done,
                   "total": time.perf_counter() - started},
        "checkpoint": str(trainer.last_checkpoint / "policy"), "config": OmegaConf.to_container(cfg, resolve=True),
    }
    write_text_atomic(run_dir / "results.json", json.dumps(results, indent=2))
    print(f"success rate {final['success_rate']:.1%} over {final['episodes']} episodes "
          f"(seeds {final['seeds'][0]}..{final['seeds'][-1]})")
    print(f"episodes reaching each subgoal: {format_rates(final['subgoal_rates'])}")
    print(f"checkpoint: {trainer.last_checkpoint / 'policy'}")


if __name__ == "__main__":
    main()
