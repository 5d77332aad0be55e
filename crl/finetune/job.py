"""``scripts/finetune.py``'s job: a frozen BC (or corrected) policy, its residual fine-tuned from reward.

:func:`check_finetune_config` refuses bad settings before anything is built; :func:`finetune` runs the
job (the BC stage first where ``init`` is unset, as ``correct.py`` does), checks the policy against the
task's env before any collection, and writes ``results.json``, ``history.csv``, ``finetune_curve.png``
and ``last/`` (the residual agent, with a copy of the frozen policy in ``last/policy/base/``).
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import asdict, fields
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from crl.finetune.agent import BASE_DIR, ResidualAgent
from crl.finetune.env import SimulatorState, residual_env_factory, residual_sizes
from crl.finetune.run import FinetuneConfig, evaluate_residual, residual_trainer
from crl.io import save_figure, spawn_pool, write_text_atomic
from crl.run_spec import RunSpec

__all__ = ["finetune_config", "check_finetune_config", "finetune", "evaluate_finetuned", "load_finetuned", "plot_finetune",
           "demo_cache_dir"]

DEMO_CACHE = "residual_demos"  # under data.dir: the expert's rows through a residual env, one directory per setting
DEMO_CACHE_VERSION = 1  # raise it whenever what a row holds changes (crl.finetune.env, run.transitions): older caches then miss


def demo_cache_dir(root: Path, task: str, init: Path, ft: FinetuneConfig, *, replan_interval: int | None, env_kwargs: dict,
                   critic_state: list[str]) -> Path:
    """Where the expert's rows through the residual env of these settings are kept (:func:`~crl.finetune.run.collect_demos`):
    ``root/residual_demos/<task>-<episodes>ep-<hash>``, the hash over all they depend on: every file of the frozen
    policy's directory (weights, config, tokenizer: its features and base actions are in every row), the residual's
    bound, re-plan interval, reward, the critic's state entries as resolved (``critic_state``), returns (gamma, n-step),
    the episodes' seeds, the env's settings and :data:`DEMO_CACHE_VERSION`."""
    import hashlib

    from crl.finetune.run import DEMO_SEED_BASE, ROW_KEYS

    files = hashlib.sha256()
    for file in sorted(f for f in Path(init).rglob("*") if f.is_file()):
        files.update(str(file.relative_to(init)).encode() + b"\0")
        with open(file, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                files.update(block)
    settings = {"version": DEMO_CACHE_VERSION, "task": task, "policy": files.hexdigest(), "alpha": ft.alpha,
                "replan_interval": replan_interval, "reward": ft.reward, "critic_state": list(critic_state), "gamma": ft.gamma,
                "n_step": ft.n_step, "episodes": ft.demo_episodes, "seeds": [DEMO_SEED_BASE, ft.seed], "env": env_kwargs,
                "rows": [str(k) for k in ROW_KEYS]}
    digest = hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:10]
    return Path(root) / DEMO_CACHE / f"{task}-{ft.demo_episodes}ep-{digest}"


def finetune_config(cfg: DictConfig) -> FinetuneConfig:
    """``finetune.*`` as a validated :class:`~crl.finetune.run.FinetuneConfig` (an unknown key is an error naming it)."""
    given = OmegaConf.to_container(cfg.finetune, resolve=True)
    known = {f.name for f in fields(FinetuneConfig)}
    unknown = sorted(set(given) - known)
    if unknown:
        raise ValueError(f"unknown finetune setting(s) {unknown}; known: {sorted(known)}")
    return FinetuneConfig(**given)


def check_finetune_config(cfg: DictConfig) -> None:
    """What ``finetune.py`` refuses before it builds anything: bad ``finetune.*`` values, a suite (one task
    per run), an ``init`` that holds no policy."""
    from crl.envs.tasks import is_suite
    from crl.pipeline import resolve_policy_dir

    finetune_config(cfg)
    if is_suite(cfg.env.id):
        raise ValueError(f"env={cfg.env.id} is a suite; finetune.py fine-tunes one task (env=<task>)")
    if cfg.init:
        resolve_policy_dir(hydra.utils.to_absolute_path(cfg.init))


def check_policy_for_task(policy, task: str, control_mode: str, init) -> None:
    """``policy``'s action size against what ``task`` takes in ``control_mode``, before any env is built (an env built
    for the policy would refuse its proprio entries first, naming neither the policy nor the task)."""
    from crl.data.lerobot import action_size
    from crl.envs import get_task

    spec = get_task(task)
    expected = action_size(control_mode, spec.num_agents)
    if expected is not None and policy.config.action_dim != expected:
        raise ValueError(f"init={init} is a policy for {policy.config.action_dim}-D actions; {spec.env_id} takes {expected}-D actions "
                         f"in {control_mode}: was it trained on another task?")


def check_policy_for_env(policy, env, init) -> None:
    """``policy`` (the frozen one) must act in ``env``: its action size, proprio size and cameras."""
    action_dim = env.base_env.action_spec.shape[-1]
    proprio_dim = env.base_env.observation_spec["observation", "state"].shape[-1]
    if (policy.config.action_dim, policy.config.proprio_dim) != (action_dim, proprio_dim):
        raise ValueError(f"init={init} is a policy for {policy.config.action_dim}-D actions and {policy.config.proprio_dim}-D state; "
                         f"{env.base_env.task.env_id} has {action_dim}-D actions and {proprio_dim}-D state: was it trained on another task?")


def load_finetuned(directory: str | Path) -> tuple[ResidualAgent, Path]:
    """A fine-tuned policy directory (``last/policy`` of a finetune run, or the run directory): the
    residual agent and its frozen base policy's directory."""
    directory = Path(directory)
    if (directory / "last" / "policy").is_dir():
        directory = directory / "last" / "policy"
    return ResidualAgent.from_pretrained(directory), directory / BASE_DIR


def _eval_worker(job: dict) -> dict:
    import warnings

    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    agent, base = load_finetuned(job["checkpoint"])
    env = residual_env_factory(job["task"], str(base), alpha=agent.config.alpha, replan_interval=agent.config.replan_interval,
                               privileged=None, env_kwargs=job["env_kwargs"])()  # the actor alone: no critic state
    try:
        return evaluate_residual(agent, env, seeds=job["seeds"], progress=False)
    finally:
        env.close()


def evaluate_finetuned(agent: ResidualAgent, task: str, *, seeds, num_envs: int = 1, env_kwargs: dict | None = None,
                       base: str | Path | None = None) -> dict:
    """The deterministic residual on ``seeds`` in ``num_envs`` spawned processes (each a contiguous block
    of seeds, so the figures equal one process's): success once per episode, subgoal rates."""
    from crl.evaluation import subgoal_rates

    seeds = list(seeds)
    num_envs = max(1, min(num_envs, len(seeds)))
    bounds = [round(i * len(seeds) / num_envs) for i in range(num_envs + 1)]
    with tempfile.TemporaryDirectory(prefix="crl-finetune-eval-") as tmp:
        checkpoint = agent.save_pretrained(Path(tmp) / "policy", base=base)
        jobs = [dict(checkpoint=str(checkpoint), task=task, seeds=seeds[a:b], env_kwargs=env_kwargs or {})
                for a, b in zip(bounds, bounds[1:])]
        if num_envs == 1:
            parts = [_eval_worker(jobs[0])]
        else:
            with spawn_pool(num_envs) as pool:
                parts = list(tqdm(pool.imap(_eval_worker, jobs), total=len(jobs), desc=f"evaluating on {task} in {num_envs} processes"))
    success = [s for p in parts for s in p["success_per_episode"]]
    flags = [f for p in parts for f in p["flags_per_episode"]]
    n = max(len(success), 1)
    return {"success_rate": sum(success) / n, "episodes": len(success), "seeds": seeds, "success_per_episode": success,
            "mean_episode_length": sum(p["mean_episode_length"] * p["episodes"] for p in parts) / n,
            "subgoal_rates": subgoal_rates(flags)}


def plot_finetune(curve: list[dict], path: Path, *, baseline: float | None = None) -> Path | None:
    """Validation success against env steps (and the frozen policy's figure as a line)."""
    if not curve:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot([p["env_steps"] for p in curve], [p["success_rate"] for p in curve], marker="o", label="residual (validation seeds)")
    if baseline is not None:
        ax.axhline(baseline, color="grey", linestyle="--", label="frozen BC policy")
    ax.set(xlabel="env steps", ylabel="success", ylim=(0, 1.02), title="residual fine-tuning")
    ax.legend(loc="lower right")
    fig.tight_layout()  # the axis labels inside the saved figure
    return save_figure(fig, path)


def finetune(cfg: DictConfig, run_dir: Path, started: float | None = None) -> dict:
    """The job of ``configs/finetune.yaml`` (see the module docstring); returns the results."""
    from crl.loggers import make_logger
    from crl.modules.policy import CompressorVLAPolicy
    from crl.pipeline import behaviour_cloning, demo_spec, eval_env_kwargs, resolve_policy_dir
    from crl.training import plot_history, write_history_csv

    started = time.perf_counter() if started is None else started
    ft = finetune_config(cfg)
    if cfg.init:
        init = resolve_policy_dir(hydra.utils.to_absolute_path(cfg.init))
    else:
        print(f"[crl.finetune] no init=: behaviour cloning first, in {cfg.bc_dir}", flush=True)
        bc_dir = Path(hydra.utils.to_absolute_path(cfg.bc_dir))
        behaviour_cloning(cfg, bc_dir)
        init = resolve_policy_dir(bc_dir)
    bc_done = time.perf_counter()
    policy = CompressorVLAPolicy.from_pretrained(init)
    replan = RunSpec.from_config(cfg, chunk_size=policy.config.chunk_size).replan_interval
    env_kwargs = eval_env_kwargs(demo_spec(cfg))
    check_policy_for_task(policy, cfg.env.id, env_kwargs["control_mode"], init)
    common = dict(alpha=ft.alpha, replan_interval=replan, reward=ft.reward, env_kwargs=env_kwargs)
    factory = residual_env_factory(cfg.env.id, str(init), privileged=ft.critic_state, **common)

    if ft.algo == "ppo":
        return _finetune_ppo(cfg, ft, run_dir, init, policy, replan, env_kwargs, started, bc_done)

    # one env in this process, before any collection: the checks, the sizes, then the validation episodes
    validation_env = residual_env_factory(cfg.env.id, policy, privileged=ft.critic_state, **common)()
    try:
        check_policy_for_env(policy, validation_env, init)
        sizes = residual_sizes(validation_env)  # an unknown finetune.critic_state name is refused here, naming the scene's
        entries = next(t for t in validation_env.transform if isinstance(t, SimulatorState)).entries
    except Exception:
        validation_env.close()
        raise
    torch.manual_seed(cfg.seed)
    agent = ResidualAgent(ft.residual_config(sizes, replan_interval=replan, privileged=[n for _, n in entries], base=str(init)))

    def validate(agent, episodes):
        return evaluate_residual(agent, validation_env, seeds=range(cfg.train.eval_seed, cfg.train.eval_seed + episodes), progress=False)

    logger = make_logger(cfg.logger.backend, run_dir, exp_name=run_dir.name, project=cfg.logger.project)
    demo_factory = residual_env_factory(cfg.env.id, str(init), privileged=ft.critic_state, expert=True, **common) if ft.demo_episodes else None
    demo_cache = demo_cache_dir(Path(hydra.utils.to_absolute_path(cfg.data.dir)), cfg.env.id, init, ft, replan_interval=replan,
                                env_kwargs=env_kwargs, critic_state=[n for _, n in entries]) if ft.demo_episodes and ft.demo_cache else None
    trainer, collection, evaluation = residual_trainer(agent, ft, factory=factory, run_dir=run_dir, task=cfg.env.id, evaluate=validate,
                                                       logger=logger, demo_factory=demo_factory, demo_cache=demo_cache,
                                                       identity={"init": str(init), "reward": ft.reward, "n_step": ft.n_step,
                                                                 "gamma": ft.gamma})
    demos = None
    try:
        resumed = trainer.maybe_resume()
        if not resumed and ft.demo_episodes:
            demos = trainer.demo_source()
            print(f"[crl.finetune] expert through the residual: {demos}", flush=True)
        if not resumed and ft.eval_episodes:
            evaluation.evaluate_now(trainer)  # step 0: the frozen policy (the residual is 0)
        trainer.run()
    finally:
        collection.shutdown()
        validation_env.close()
    finetune_done = time.perf_counter()
    write_history_csv(trainer.history, run_dir / "history.csv")
    plot_history(trainer.history, run_dir / "training_curve.png")
    final = evaluate_finetuned(agent, cfg.env.id, seeds=range(cfg.eval.seed, cfg.eval.seed + cfg.eval.episodes),
                               num_envs=cfg.eval.num_envs, env_kwargs=env_kwargs, base=init)
    baseline = _bc_figure(init)
    plot_finetune(evaluation.curve, run_dir / "finetune_curve.png", baseline=baseline)
    eval_done = time.perf_counter()
    results = {
        "task": cfg.env.id, "init": str(init), "algo": ft.algo, "success_rate": final["success_rate"],
        "success": "once per episode (episodes end at success)", "episodes": final["episodes"],
        "eval_seeds": [final["seeds"][0], final["seeds"][-1]], "subgoal_rates": final["subgoal_rates"],
        "mean_episode_length": final["mean_episode_length"], "bc_success_rate": baseline,
        "env_steps": collection.env_steps, "updates": trainer.step, "train_episodes": collection.episodes,
        "train_success": collection.successes / max(collection.episodes, 1), "demos": demos,
        "updates_per_env_step": trainer.step / max(collection.env_steps, 1), "validation": evaluation.curve, "collection": collection.curve,
        "wall_s": {"bc": bc_done - started, "demos": demos["wall_s"] if demos else 0.0, "collect": collection.collect_s,
                   "validation": evaluation.eval_s,
                   "update": finetune_done - bc_done - collection.collect_s - evaluation.eval_s - (demos["wall_s"] if demos else 0.0),
                   "eval": eval_done - finetune_done,
                   "total": eval_done - started},
        "env_steps_per_s": collection.env_steps / max(collection.collect_s, 1e-9),
        "checkpoint": str(trainer.last_checkpoint / "policy"), "finetune": asdict(ft),
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    write_text_atomic(run_dir / "results.json", json.dumps(results, indent=2))
    logger.close()
    return results


def _bc_figure(init: Path) -> float | None:
    """The frozen policy's own held-out success, where its run directory's ``results.json`` holds it."""
    for candidate in (init.parent.parent / "results.json", init.parent / "results.json"):
        if candidate.is_file():
            return json.loads(candidate.read_text()).get("success_rate")
    return None


def _finetune_ppo(cfg: DictConfig, ft: FinetuneConfig, run_dir: Path, init: Path, policy, replan: int | None, env_kwargs: dict,
                  started: float, bc_done: float) -> dict:
    """``finetune.algo=ppo``: chunk-level PPO on the VLA itself (:mod:`crl.finetune.ppo`)."""
    from crl.evaluation import evaluate
    from crl.finetune.agent import PRIVILEGED_KEY
    from crl.finetune.ppo import ChunkPPOAgent, chunk_env_factory, ppo_trainer
    from crl.loggers import make_logger
    from crl.modules.policy import CompressorVLAPolicy
    from crl.training import plot_history, write_history_csv

    steps = replan or policy.config.chunk_size
    factory = chunk_env_factory(cfg.env.id, policy, steps=steps, privileged=ft.critic_state, env_kwargs=env_kwargs)
    probe = factory()  # the checks and the value's input size, before any collection
    try:
        check_policy_for_env(policy, probe, init)
        privileged_dim = probe.observation_spec[PRIVILEGED_KEY].shape[-1]
    finally:
        probe.close()
    agent = ChunkPPOAgent(policy.model, ft.ppo.settings(steps=steps, action_dim=policy.config.action_dim, privileged_dim=privileged_dim,
                                                        gamma=ft.gamma))
    logger = make_logger(cfg.logger.backend, run_dir, exp_name=run_dir.name, project=cfg.logger.project)
    trainer, collection = ppo_trainer(agent, ft.ppo, factory=factory, decisions=-(-ft.env_steps // steps), lr=ft.lr, run_dir=run_dir,
                                      task=cfg.env.id, seed=cfg.seed, logger=logger, log_every=ft.log_every)
    try:
        trainer.maybe_resume()
        trainer.run()
    finally:
        collection.shutdown()
    finetune_done = time.perf_counter()
    write_history_csv(trainer.history, run_dir / "history.csv")
    plot_history(trainer.history, run_dir / "training_curve.png")
    final = evaluate(CompressorVLAPolicy(agent.vla).eval(), cfg.env.id, episodes=cfg.eval.episodes, seed=cfg.eval.seed, replan_interval=replan,
                     stop_on_success=True, env_kwargs=env_kwargs, num_envs=cfg.eval.num_envs)
    eval_done = time.perf_counter()
    results = {
        "task": cfg.env.id, "init": str(init), "algo": "ppo", "success_rate": final["success_rate"],
        "success": "once per episode (episodes end at success)", "episodes": final["episodes"],
        "eval_seeds": [final["seeds"][0], final["seeds"][-1]], "subgoal_rates": final["subgoal_rates"],
        "mean_episode_length": final["mean_episode_length"], "bc_success_rate": _bc_figure(init),
        "env_steps": collection.env_steps, "decisions": collection.decisions, "updates": trainer.step,
        "train_episodes": collection.episodes, "train_success": collection.successes / max(collection.episodes, 1),
        "wall_s": {"bc": bc_done - started, "collect": collection.collect_s, "update": finetune_done - bc_done - collection.collect_s,
                   "eval": eval_done - finetune_done, "total": eval_done - started},
        "env_steps_per_s": collection.env_steps / max(collection.collect_s, 1e-9),
        "checkpoint": str(trainer.last_checkpoint / "policy" / "vla"), "finetune": asdict(ft),
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    write_text_atomic(run_dir / "results.json", json.dumps(results, indent=2))
    logger.close()
    return results
