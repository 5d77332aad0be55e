"""Closed-loop correction (DAgger) of a behaviour-cloned policy, through a TorchRL collector.

    python scripts/correct.py env=StackCube [init=runs/bc/<run>] [correct.rounds=4] [buffer.capacity=N]
    python scripts/correct.py env=ColorSuite init=runs/bc/<suite run>   # a suite: every task's share of each round
    torchrun --nproc_per_node=2 scripts/correct.py env=StackCube      # every rank collects its share, trains data-parallel

Without init= it first runs the BC defaults (scripts/bc.py's run, in bc_dir). On a suite (``env.tasks``:
some of its tasks) each round's frames are split over the tasks as evenly as the collectors allow, one
collector each, their episodes taking the training phrasings in turn; rounds evaluate correct.eval_episodes
over all the tasks (rounded up to a multiple of their number), the final evaluation eval.episodes per task
and phrasing set, as scripts/bc.py's does. Each round collects with the policy beta-mixed with the
privileged expert, labels every visited state with the expert's chunk, trains on demos + labels,
evaluates on the validation seeds (from train.eval_seed; the final evaluation's from eval.seed never
share an episode with them), and checkpoints (policy,
optimizer, buffer, round) atomically: rerunning resumes after the last completed round. Ends with
eval.episodes held-out episodes; writes results.json, rounds.csv and correction_curve.png. Under
torchrun, rank 0 alone evaluates, logs and checkpoints (see crl.correction).
"""

import json
import os
import time
from dataclasses import replace
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from crl import keys
from crl.correction import REPLAY_MODES, CorrectionConfig, DAgger, plot_rounds, write_rounds_csv
from crl.distributed import Distributed, resolve_device
from crl.envs import get_task
from crl.experts import check_expert
from crl.envs.tasks import is_suite
from crl.evaluation import SUCCESS_REPORTED, evaluate, evaluate_suite, with_task_success
from crl.io import write_text_atomic
from crl.loggers import make_logger
from crl.modules import CompressorVLAPolicy
from crl.pipeline import (batch_augment, behaviour_cloning, check_config, eval_env_kwargs, final_evaluation, instruction_set_results, load_demos,
                          print_results, resolve_policy_dir, suite_tasks, task_replan_interval, train_config)


@hydra.main(config_path="../configs", config_name="correct", version_base="1.3")
def main(cfg: DictConfig) -> None:
    started = time.perf_counter()
    run_dir = Path(hydra.utils.to_absolute_path(cfg.checkpoint_dir))
    tasks = suite_tasks(cfg)  # an unknown env fails here, naming the known ones
    # the expert labels every state: checked before the BC stage, not after it (none are collected with
    # correct.frames_per_round=0, the demos-only control)
    if cfg.correct.frames_per_round:
        for name in tasks:
            task = get_task(name)
            check_expert(task.env_id, cfg.env.control_mode or task.control_mode, what=f"correct.py env={name}")
    check_config(cfg, script="correct.py")
    if not cfg.init:  # the BC run it makes first
        check_config(OmegaConf.merge(cfg, {"checkpoint_dir": cfg.bc_dir}), script="correct.py")
    if cfg.replay not in REPLAY_MODES:
        raise ValueError(f"replay={cfg.replay!r}; expected one of {list(REPLAY_MODES)}")
    # checked now, before any demo or training; the corrections' share of the capacity is known once the demos are
    correct_cfg = CorrectionConfig.from_config(cfg)
    train_cfg = train_config(cfg)
    correct_cfg.check_processes(int(os.environ.get("WORLD_SIZE", "1")), train_cfg.strategy, tasks)  # before the BC stage, not after it
    dist = Distributed.from_environment(cfg.device)  # one process, or this rank of a torchrun job
    try:
        correct(cfg, run_dir, correct_cfg, train_cfg, dist, started)
    finally:
        dist.close()


def correct(cfg: DictConfig, run_dir: Path, correct_cfg: CorrectionConfig, train_cfg, dist: Distributed, started: float) -> None:
    tasks, suite = suite_tasks(cfg), is_suite(cfg.env.id)
    task = get_task(tasks[0])
    if cfg.init:
        init = resolve_policy_dir(hydra.utils.to_absolute_path(cfg.init))
    else:
        print(f"[crl.correct] no init=: behaviour cloning first, in {cfg.bc_dir}", flush=True)
        bc_dir = Path(hydra.utils.to_absolute_path(cfg.bc_dir))
        behaviour_cloning(cfg, bc_dir, dist)
        dist.barrier()  # the other ranks wait for rank 0's final evaluation of the BC stage
        init = resolve_policy_dir(bc_dir)
    bc_done = time.perf_counter()
    policy = CompressorVLAPolicy.from_pretrained(init)
    vision = policy.config.vision
    if vision.image_size != cfg.env.image_size:  # before the demos of the wrong size are loaded (or rendered)
        raise ValueError(f"init={init} is a policy for {vision.image_size} px frames; env.image_size={cfg.env.image_size} "
                         f"(it follows model.vision.image_size): add model.vision.image_size={vision.image_size} "
                         f"model.vision.patch_size={vision.patch_size}")
    spec, dataset = load_demos(cfg, dist)
    torch.manual_seed(cfg.seed)  # every rank's sampler (the buffers draw from torch's generator): the same global batches
    action_dim, proprio_dim = dataset.data[keys.ACTION_CHUNK_KEY].shape[-1], dataset.data[keys.STATE_KEY].shape[-1]
    if (policy.config.action_dim, policy.config.proprio_dim) != (action_dim, proprio_dim) or list(policy.config.cameras) != list(spec.cameras):
        raise ValueError(f"init={init} is a policy for {policy.config.action_dim}-D actions, {policy.config.proprio_dim}-D state "
                         f"and cameras {list(policy.config.cameras)}; {cfg.env.id} has {action_dim}-D actions, "
                         f"{proprio_dim}-D state and cameras {list(spec.cameras)}: was it trained on another task?")
    if cfg.buffer.capacity <= len(dataset.data):
        raise ValueError(f"buffer.capacity={cfg.buffer.capacity} must exceed the {len(dataset.data)} demo rows it keeps")
    correct_cfg = replace(correct_cfg, capacity=cfg.buffer.capacity - len(dataset.data))

    env_kwargs = eval_env_kwargs(spec)

    def held_out(p, episodes):  # each round's, on the validation seeds; a suite: the episodes split over its tasks
        common = dict(seed=cfg.train.eval_seed, replan_interval=task_replan_interval(tasks, cfg.train.replan_interval, p.config.chunk_size),
                      exclude_seeds=dataset.seeds, stop_on_success=True, env_kwargs=env_kwargs, num_envs=cfg.eval.num_envs)
        if suite:  # at least the episodes asked, the same number per task (20 over 6 tasks: 4 each), over its phrasings in turn
            return with_task_success(evaluate_suite(p, tasks, episodes=-(-episodes // len(tasks)), **common))
        return evaluate(p, cfg.env.id, episodes=episodes, **common)

    logger = make_logger(cfg.logger.backend, run_dir, exp_name=run_dir.name, project=cfg.logger.project) if dist.is_main else None
    dagger = DAgger(policy, dataset, correct_cfg, train_cfg, run_dir=run_dir, task=cfg.env.id, tasks=tasks if suite else None,
                    evaluate=held_out,
                    logger=logger, env_kwargs=env_kwargs, replay=cfg.replay, augment=batch_augment(cfg),
                    device=resolve_device(cfg.device, local_rank=dist.local_rank), dist=dist)
    dagger.maybe_resume()
    rounds = dagger.run()
    correct_done = time.perf_counter()
    if not dist.is_main:  # it collected its shares and trained; rank 0 evaluates and reports
        return
    write_rounds_csv(rounds, run_dir / "rounds.csv")
    plot_rounds(rounds, run_dir / "correction_curve.png")

    # the policy, or its moving average (correct.ema_decay)
    final, by_set = final_evaluation(dagger.trainer.evaluation_policy(), cfg, dataset, env_kwargs)
    results = {
        "task": cfg.env.id, "instruction": task.instruction if by_set is None else dataset.instructions,
        "compressor": cfg.compressor.variant, "init": str(init),
        "replay": cfg.replay, "processes": dist.world_size, "success_rate": final["success_rate"], "success": SUCCESS_REPORTED,
        "success_at_end": final["success_at_end"] if cfg.eval.full_episodes else None, "episodes": final["episodes"],
        "subgoal_rates": final["subgoal_rates"], "mean_episode_length": final["mean_episode_length"],
        "eval_seeds": [final["seeds"][0], final["seeds"][-1]], "rounds": rounds,
        "correction_rows": len(dagger.replay.corrections), "demo_rows": len(dagger.replay.demos),
        "bytes_per_row": dagger.bytes_per_row,
        "wall_s": {"bc": bc_done - started, "correct": correct_done - bc_done, "eval": time.perf_counter() - correct_done,
                   "total": time.perf_counter() - started},
        "checkpoint": str(dagger.trainer.last_checkpoint / "policy"), "config": OmegaConf.to_container(cfg, resolve=True),
    }
    if by_set is not None:  # success per task, per phrasing, for each phrasing set (success_rate: the first set's average)
        results["instruction_sets"] = instruction_set_results(by_set)
    write_text_atomic(run_dir / "results.json", json.dumps(results, indent=2))
    logger.close()
    print_results(results)


if __name__ == "__main__":
    main()
