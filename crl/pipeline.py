"""The steps ``scripts/bc.py`` and ``scripts/correct.py`` share, from a Hydra config (``configs/bc.yaml``).

- :func:`load_demos`: the demo cache the config names (built if missing) and its training rows (for a
  suite, ``env=ColorSuite``, every task's cache and their rows together, each row with its instruction);
- :func:`behaviour_cloning`: demos -> policy -> checkpoints -> held-out evaluation -> ``results.json``;
- :func:`correct`: the BC stage (where ``init`` is unset), then DAgger rounds -> held-out evaluation -> ``results.json``.
"""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Sequence
from pathlib import Path

import hydra
import torch
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from crl import keys
from crl.data.dataset import READ_SOURCES, DemoDataset, DemoDatasetSpec, build_demo_dataset, combine_datasets, load_demo_dataset
from crl.data.demos import expert_seed_limit
from crl.data.sources import DATASET_SOURCES
from crl.distributed import Distributed, resolve_device
from crl.envs import get_task
from crl.envs.tasks import INSTRUCTION_SETS, get_suite, is_suite
from crl.evaluation import SUCCESS_REPORTED, evaluate, evaluate_suite, format_rates, validation
from crl.io import write_text_atomic
from crl.loggers import make_logger
from crl.modules import CompressorVLAPolicy
from crl.modules.factory import policy_from_config
from crl.run_spec import RunSpec
from crl.training import CurriculumConfig, TrainConfig, Trainer, behaviour_cloning_trainer, plot_history, write_history_csv

__all__ = ["check_config", "check_correct_config", "check_run_directory", "CheckRunDirectory", "train_config", "curriculum_config", "demo_spec", "demo_specs", "suite_tasks", "eval_instruction_sets", "load_demos", "eval_env_kwargs", "final_evaluation",
           "instruction_set_results", "print_results", "behaviour_cloning", "correct", "resolve_policy_dir"]


def resolve_policy_dir(path: str | Path) -> Path:
    """A policy directory (``save_pretrained``), given it or a run directory (its ``last/policy``, said so).

    Example:
        >>> resolve_policy_dir("runs/bc/PickCube-stc_src-seed0")  # -> runs/bc/PickCube-stc_src-seed0/last/policy
    """
    from crl.modules.vla import CONFIG_FILE

    path = Path(path)
    if (path / CONFIG_FILE).is_file():
        return path
    if (path / "last" / "policy" / CONFIG_FILE).is_file():
        print(f"[crl] {path} is a run directory: using its last policy, {path / 'last' / 'policy'}", flush=True)
        return path / "last" / "policy"
    raise FileNotFoundError(f"{path} holds no policy: expected a policy directory (with {CONFIG_FILE}) "
                            f"or a run directory (with last/policy/{CONFIG_FILE})")


def check_run_directory(value: str) -> Path:
    """``checkpoint_dir`` as an absolute path that is, or can be made, a writable directory; else an
    error naming the value and the part of it that is in the way (checked before anything is written)."""
    path = Path(value).expanduser().absolute()
    for part in (path, *path.parents):
        if part.exists():
            if not part.is_dir():
                raise NotADirectoryError(f"checkpoint_dir={value}: {part} is a file; expected a directory there "
                                         "(or nothing, for the run to create)")
            if not os.access(part, os.W_OK | os.X_OK):
                raise PermissionError(f"checkpoint_dir={value}: {part} is not writable")
            return path
    return path


class CheckRunDirectory(Callback):
    """Hydra callback (``hydra.callbacks`` in ``configs/bc.yaml``): everything a run can check, checked
    before Hydra creates its run directory inside ``checkpoint_dir``, so a refused run writes nothing:
    :func:`check_run_directory` (a ``checkpoint_dir`` under a regular file would otherwise fail with a
    bare ``NotADirectoryError``), then :func:`check_correct_config` for ``configs/correct.yaml``'s
    runs or :func:`check_config` for ``bc.py``'s. Hydra turns a callback's exceptions into warnings and
    goes on, so a refusal ends the process (``SystemExit``) with the message."""

    def on_run_start(self, config: DictConfig, **kwargs) -> None:
        try:
            check_run_directory(str(config.checkpoint_dir))
            script = config.hydra.job.name if "hydra" in config else None  # the entry point: bc or correct
            if script == "correct":
                check_correct_config(config)
            elif script == "finetune":
                from crl.finetune.job import check_finetune_config

                check_config(config, script="finetune.py")
                check_finetune_config(config)
            elif script == "bc":
                check_config(config, script="bc.py")
        except (OSError, ValueError, KeyError) as error:
            raise SystemExit(f"Error: {error}") from None


def check_correct_config(cfg: DictConfig) -> None:
    """:func:`check_config` for ``configs/correct.yaml`` (its BC stage's too, where ``init`` is unset), and
    what the correction adds: the expert for every task collected, the replay mode, ``correct.*`` and
    how a round splits over this job's processes."""
    import os

    from crl.correction import REPLAY_MODES, CorrectionConfig
    from crl.experts import check_expert

    tasks = suite_tasks(cfg)  # an unknown env fails here, naming the known ones
    if cfg.correct.frames_per_round:  # the expert labels every state (none are collected by the demos-only control)
        env = OmegaConf.to_container(cfg.env, resolve=True)
        for name in tasks:
            run = RunSpec.resolve(name, env=env)
            check_expert(run.env_id, run.control_mode, what=f"correct.py env={name}")
    check_config(cfg, script="correct.py")
    if not cfg.init:  # the BC run it makes first
        check_config(OmegaConf.merge(cfg, {"checkpoint_dir": cfg.bc_dir}), script="correct.py")
    if cfg.replay not in REPLAY_MODES:
        raise ValueError(f"replay={cfg.replay!r}; expected one of {list(REPLAY_MODES)}")
    CorrectionConfig.from_config(cfg).check_processes(int(os.environ.get("WORLD_SIZE", "1")), train_config(cfg).strategy, tasks)


def check_config(cfg: DictConfig, *, script: str = "bc.py") -> None:
    """Every setting of ``configs/bc.yaml`` (and what ``correct.yaml`` adds to it) checked before any
    demo is planned or model built: each error names the key, the value and what was expected.

    Cheap by construction: dataclasses validate themselves, nothing is simulated or allocated.
    """
    from crl.modules.factory import policy_config

    task = get_task(suite_tasks(cfg)[0])  # an unknown env, naming the known ones
    resolve_device(cfg.device)  # cuda where none is visible, or not a device at all
    if cfg.env.num_envs != 1:
        raise ValueError(f"env.num_envs={cfg.env.num_envs}: scripts/{script} trains in one process and does not read it; "
                         f"set eval.num_envs=N for N evaluation processes")
    curriculum_config(cfg, train_config(cfg).steps)  # steps, batch, rates; the curriculum's shares and steps
    batch_augment(cfg)  # recolouring only where the tasks are the colour suite's
    specs = demo_specs(cfg)  # source, counts, demo_path, cameras and views (every task of a suite alike)
    spec = specs[0]
    sets = eval_instruction_sets(cfg)
    for name in suite_tasks(cfg):
        for which in sets:
            get_task(name).phrasings(which)  # a task without held-out phrasings, named
    if cfg.data.num_procs < 1:
        raise ValueError(f"data.num_procs={cfg.data.num_procs} must be >= 1")
    if spec.source in READ_SOURCES:  # every file read now, before training (and before Hydra writes its run directory)
        check_dataset(cfg, spec)
    elif cfg.data.get("path"):
        raise ValueError(f"data.path={cfg.data.path} names a dataset directory, which only data.source="
                         f"{' or '.join(READ_SOURCES)} reads (here data.source={cfg.data.source})")
    action_dim = 4 * task.num_agents
    config = policy_config(cfg.model, cfg.compressor, action_dim=action_dim, cameras=list(spec.cameras))  # k, w, sizes
    if config.text_encoder.pretrained:  # a missing package or directory now, not after the demos are built
        from crl.modules.text import check_text_encoder

        check_text_encoder(config.text_encoder.pretrained)
    for key in ("episodes", "num_envs"):
        if cfg.eval[key] < 1:
            raise ValueError(f"eval.{key}={cfg.eval[key]} must be >= 1")
    check_seed_blocks(cfg, specs)
    if cfg.logger.backend not in ("wandb", "csv"):
        raise ValueError(f"logger.backend={cfg.logger.backend!r}; expected 'wandb' or 'csv'")
    run_dir = check_run_directory(hydra.utils.to_absolute_path(cfg.checkpoint_dir))
    last = run_dir / "last"
    if last.exists() and not last.is_dir():
        raise NotADirectoryError(f"checkpoint_dir={cfg.checkpoint_dir}: {last} is a file, where the run keeps its last "
                                 "checkpoint (a directory); move it away or choose another checkpoint_dir")


def check_seed_blocks(cfg: DictConfig, specs: Sequence[DemoDatasetSpec]) -> None:
    """The three seed blocks of a run kept apart: the demos' (each task's ``specs``, from 0 up, as far
    as the expert may try: :func:`crl.data.demos.expert_seed_limit`), the in-training and per-round
    evaluations' from ``train.eval_seed`` (validation) and the final evaluation's from ``eval.seed`` (test)."""
    val_episodes = max(cfg.train.eval_episodes, cfg.get("correct", {}).get("eval_episodes", 0))
    blocks = {"train.eval_seed": (cfg.train.eval_seed, val_episodes), "eval.seed": (cfg.eval.seed, cfg.eval.episodes)}
    demos = max(spec.num_demos for spec in specs)
    demo_end = expert_seed_limit(demos)
    for key, (first, count) in blocks.items():
        if first < demo_end:
            raise ValueError(f"{key}={first} lies among the seeds the demos may use (0..{demo_end - 1} for {demos} demos); "
                             f"expected a seed >= {demo_end}")
    (a, n), (b, m) = blocks.values()
    if a < b + m and b < a + n:
        raise ValueError(f"train.eval_seed={a} (validation: {n} episodes) overlaps eval.seed={b} (test: {m} episodes): "
                         "the curves and the reported figure would share episodes; expected disjoint blocks "
                         "(the defaults: 2000000 and 1000000)")


def runtime_settings(trainer: Trainer) -> dict:
    """What this process ran with that changes speed, not results: torch's threads and the optimizer's kernel."""
    return {"threads": torch.get_num_threads(), "interop_threads": torch.get_num_interop_threads(), "fused_adamw": trainer.updater.fused}


def train_config(cfg: DictConfig) -> TrainConfig:
    """``train.*`` and ``optim.*`` as a :class:`TrainConfig`; ``train.steps: null`` and ``train.replan_interval:
    null`` take the run's (:class:`~crl.run_spec.RunSpec`: the task's, a suite's longest training)."""
    train = OmegaConf.to_container(cfg.train)
    run = RunSpec.from_config(cfg)  # train.replan_interval checked against model.chunk_size there
    train["steps"], train["replan_interval"] = run.train_steps, run.replan_interval
    return TrainConfig(**train, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay,
                       batch_size=cfg.optim.batch_size, grad_clip=cfg.optim.grad_clip, backbone_lr=cfg.optim.get("backbone_lr"),
                       fused=cfg.optim.get("fused", True))


def curriculum_config(cfg: DictConfig, steps: int | None = None) -> CurriculumConfig:
    """``curriculum.*`` (``configs/curriculum/``) as a :class:`CurriculumConfig`, checked against a run of
    ``steps`` steps where given."""
    curriculum = CurriculumConfig(**OmegaConf.to_container(cfg.curriculum))
    return curriculum.check(steps) if steps is not None else curriculum


def batch_augment(cfg: DictConfig):
    """What the trainer applies to each sampled batch: ``curriculum.recolour_share > 0``: the colour
    suite's cube colours permuted in that share of rows (:class:`~crl.data.recolour.CubeRecolour`);
    ``curriculum.synonym_share > 0``: the colour words of that share of rows replaced by training synonyms
    (:class:`~crl.data.instructions.InstructionSynonyms`, after the recolouring); ``curriculum.word_dropout > 0``:
    every other word of each row's instruction dropped with that chance (:class:`~crl.data.instructions.WordDropout`,
    last); several: in that order in a :class:`~crl.data.instructions.Chain`; ``None`` otherwise. Refused
    for a task that is not one of the colour suite's, and for a training synonym that a held-out phrasing
    of the tasks uses."""
    curriculum = curriculum_config(cfg)  # the shares validated there
    if not curriculum.augments:
        return None
    from crl.data.instructions import Chain, InstructionSynonyms, WordDropout
    from crl.data.recolour import CubeRecolour
    from crl.envs.tasks import COLOR_RGBA, COLOR_TRAIN_SYNONYMS, COLORS, color_tasks

    tasks = suite_tasks(cfg)
    others = [task for task in tasks if task not in color_tasks()]
    for name, share, does in (("recolour_share", curriculum.recolour_share, "permutes the colour suite's cube colours"),
                              ("synonym_share", curriculum.synonym_share, "rewrites the colour suite's colour words"),
                              ("word_dropout", curriculum.word_dropout, "keeps only the colour suite's colour words for sure")):
        if share and others:
            raise ValueError(f"curriculum.{name}={share} {does}, but env={cfg.env.id} trains "
                             f"{others}, which are not colour-suite tasks ({list(color_tasks())}); set curriculum.{name}=0")
    augments = []
    if curriculum.recolour_share:
        augments.append(CubeRecolour(COLOR_RGBA, curriculum.recolour_share))
    if curriculum.synonym_share:
        synonyms = InstructionSynonyms(COLOR_TRAIN_SYNONYMS, curriculum.synonym_share)
        for task in tasks:
            for text in get_task(task).heldout_instructions:
                seen = sorted(synonyms.words & set(re.findall(r"\w+", text)))
                if seen:  # evaluating on a word trained on would not be a held-out paraphrase
                    raise ValueError(f"training synonym(s) {seen} appear in {task}'s held-out phrasing {text!r}: "
                                     "COLOR_TRAIN_SYNONYMS must be disjoint from every held-out word")
        augments.append(synonyms)
    if curriculum.word_dropout:  # the palette words and their synonyms say which cube: never dropped
        augments.append(WordDropout(curriculum.word_dropout, keep={*COLORS, *(w for ws in COLOR_TRAIN_SYNONYMS.values() for w in ws)}))
    return augments[0] if len(augments) == 1 else Chain(*augments)


def suite_tasks(cfg: DictConfig) -> tuple[str, ...]:
    """The tasks the config trains on: ``env.id`` alone, or a suite's (``env.tasks``: some of them)."""
    return get_suite(cfg.env.id, cfg.env.get("tasks"))


def eval_instruction_sets(cfg: DictConfig) -> list[str]:
    """``eval.instructions``: the phrasing sets the final evaluation runs, e.g. ``[train, heldout]``;
    ``null``: ``train``, and ``heldout`` too where every task has held-out phrasings."""
    value = cfg.eval.get("instructions")
    if value is None:
        tasks = [get_task(name) for name in suite_tasks(cfg)]
        return ["train"] + (["heldout"] if all(t.heldout_instructions for t in tasks) else [])
    sets = [value] if isinstance(value, str) else list(value)
    bad = [v for v in sets if v not in INSTRUCTION_SETS]
    if not sets or bad:
        raise ValueError(f"eval.instructions={value}; expected some of {list(INSTRUCTION_SETS)}")
    return sets


def demo_specs(cfg: DictConfig) -> list[DemoDatasetSpec]:
    """One demo spec per task of the config's env (a suite: every task, ``data.num_demos`` split
    evenly over them, rounded up; ``data.num_demos: null``: each task's own, ``TaskSpec.num_demos``).
    The tasks of one policy must render and act alike."""
    tasks = suite_tasks(cfg)
    if len(tasks) > 1 and cfg.data.source in READ_SOURCES:
        raise ValueError(f"data.source={cfg.data.source} with env={cfg.env.id}: one dataset directory is one task's demos; "
                         "train a suite from each task's own demos")
    if len(tasks) > 1 and cfg.data.demo_path:
        raise ValueError(f"data.demo_path={cfg.data.demo_path} with env={cfg.env.id}: one trajectory file cannot be the "
                         f"demos of {len(tasks)} tasks; a suite's demos come from each task's source")
    total = cfg.data.num_demos  # None: each task's own (demo_spec)
    specs = [demo_spec(cfg, task=task, num_demos=None if total is None else -(-total // len(tasks))) for task in tasks]
    for spec in specs[1:]:
        for name in ("control_mode", "cameras", "robot_uids", "camera_views", "image_size"):
            if getattr(spec, name) != getattr(specs[0], name):
                raise ValueError(f"suite {cfg.env.id}: {spec.task} has {name}={getattr(spec, name)} but {specs[0].task} has "
                                 f"{getattr(specs[0], name)}; one policy needs the same for every task")
    return specs


def dataset_path(cfg: DictConfig) -> Path:
    """``data.path`` (absolute), which a ``data.source`` of ``READ_SOURCES`` needs."""
    if not cfg.data.get("path"):
        raise ValueError(f"data.source={cfg.data.source} reads {DATASET_SOURCES[cfg.data.source].holds}: set data.path=DIR "
                         "(docs/datasets.md)")
    return Path(hydra.utils.to_absolute_path(cfg.data.path))


def dataset_features(cfg: DictConfig):
    """``data.<source>`` (e.g. ``data.lerobot``: :class:`crl.data.lerobot.LeRobotFeatures`): the dataset's feature for each of crl's."""
    given = cfg.data.get(cfg.data.source)
    return DATASET_SOURCES[cfg.data.source].features(OmegaConf.to_container(given, resolve=True) if given is not None else None)


def dataset_summary(cfg: DictConfig) -> dict:
    """What the spec takes from the dataset of ``data.path``, cheaply: its ``episodes`` and ``frame_stride``."""
    return DATASET_SOURCES[cfg.data.source].summary(dataset_path(cfg), dataset_features(cfg))


def check_dataset(cfg: DictConfig, spec: DemoDatasetSpec) -> None:
    """The dataset of ``data.path`` holds what this run reads (:func:`crl.data.lerobot.check_lerobot_dataset`,
    :func:`crl.data.rlds.check_rlds_dataset`): the task's cameras at ``env.image_size``, its state entries, actions of
    its control mode's size, readable files; and for crl's LeRobot export, the task, control mode, robot and views it
    was made with."""
    from crl.data.lerobot import action_size

    run = RunSpec.resolve(spec.task, env=OmegaConf.to_container(cfg.env, resolve=True))
    needs = dict(cameras=list(spec.cameras), image_size=spec.image_size, action_dim=action_size(spec.control_mode, get_task(spec.task).num_agents),
                 proprio=run.proprio, num_demos=cfg.data.num_demos)
    recorded_as = {"task": spec.task, "control_mode": spec.control_mode, "robot_uids": spec.robot_uids, "camera_views": spec.camera_views}
    DATASET_SOURCES[spec.source].check(dataset_path(cfg), dataset_features(cfg), needs, recorded_as)


def _demo_count(given: int | None, configured: int | None, task: str) -> int:
    """The first of ``given`` and ``data.num_demos`` that is set, else the task's own; 0 stays 0 (refused by the spec)."""
    for count in (given, configured):
        if count is not None:
            return count
    return get_task(task).num_demos


def demo_spec(cfg: DictConfig, task: str | None = None, num_demos: int | None = None) -> DemoDatasetSpec:
    if task is None and is_suite(cfg.env.id):
        raise ValueError(f"env={cfg.env.id} is a suite: use demo_specs (one spec per task)")
    frame_stride = cfg.data.frame_stride
    if cfg.data.source in READ_SOURCES:  # the rows a dataset directory holds: its episodes (or data.num_demos), its stride
        summary = dataset_summary(cfg)
        frame_stride, num_demos = summary["frame_stride"], num_demos or cfg.data.num_demos or summary["episodes"]
    return DemoDatasetSpec(
        task=task or cfg.env.id, num_demos=_demo_count(num_demos, cfg.data.num_demos, task or cfg.env.id),
        image_size=cfg.env.image_size,
        frame_stride=frame_stride,
        control_mode=cfg.env.control_mode, cameras=cfg.env.cameras, robot_uids=cfg.env.robot_uids,
        camera_views=OmegaConf.to_container(cfg.env.camera_views) if cfg.env.camera_views is not None else None,
        demo_path=hydra.utils.to_absolute_path(cfg.data.demo_path) if cfg.data.demo_path else None,
        source=cfg.data.source, expert_noise=cfg.data.get("expert_noise", 0.0),
        expert_detour=cfg.data.get("expert_detour", 0),
    )


def load_demos(cfg: DictConfig, dist: Distributed | None = None) -> tuple[DemoDatasetSpec, DemoDataset]:
    """The config's demo rows (the cache is built on first use), with the task's proprio entries.

    Under torchrun rank 0 builds the cache while the other ranks wait, then every rank loads it."""
    dist = dist or Distributed()
    specs = demo_specs(cfg)
    if specs[0].source in READ_SOURCES:  # a dataset directory: its rows made as a cache's (crl.data.dataset.demo_rows)
        spec = specs[0]
        proprio = RunSpec.resolve(spec.task, env=OmegaConf.to_container(cfg.env, resolve=True)).proprio
        load = DATASET_SOURCES[spec.source].load
        return spec, load(dataset_path(cfg), dataset_features(cfg), chunk_size=cfg.model.chunk_size, cameras=list(spec.cameras),
                          proprio=list(proprio) if proprio is not None else None, num_demos=spec.num_demos, task=spec.task)
    root = hydra.utils.to_absolute_path(cfg.data.dir)
    parts = []
    for spec in specs:
        cache = build_demo_dataset(spec, root, num_procs=cfg.data.num_procs) if dist.is_main else None
        dist.barrier()
        if cache is None:  # the other ranks, once rank 0's cache exists: found, not built
            cache = build_demo_dataset(spec, root, num_procs=cfg.data.num_procs)
        proprio = RunSpec.resolve(spec.task, env=OmegaConf.to_container(cfg.env, resolve=True)).proprio
        dataset = load_demo_dataset(cache, chunk_size=cfg.model.chunk_size, proprio=list(proprio) if proprio is not None else None,
                                    num_demos=spec.num_demos)
        parts.append((dataset, get_task(spec.task).instructions))
    if len(parts) == 1 and len(parts[0][1]) == 1:  # one task, one phrasing: its rows as they are
        return specs[0], parts[0][0]
    return specs[0], combine_datasets(parts)


def eval_env_kwargs(spec: DemoDatasetSpec) -> dict:
    """Evaluation envs see what the demos saw: the same control mode and robot (cameras and their
    views come from the policy's config)."""
    return {"control_mode": spec.control_mode, "robot_uids": spec.robot_uids}


def final_evaluation(policy, cfg: DictConfig, dataset: DemoDataset, env_kwargs: dict) -> tuple[dict, dict | None]:
    """A run's final evaluation: ``eval.episodes`` held-out episodes from ``eval.seed`` (the demos' seeds
    excluded). One task with one instruction: :func:`~crl.evaluation.evaluate`, and ``None``; a suite
    (or held-out phrasings asked for): :func:`~crl.evaluation.evaluate_suite` on every task for each phrasing
    set of ``eval.instructions``, ``eval.episodes`` per task, and the results by set (the first set's is
    returned first: its rates are the tasks' means, its ``subgoal_rates`` the success of each task, or
    for one task under several phrasings that task's subgoals)."""
    run = RunSpec.from_config(cfg, chunk_size=policy.config.chunk_size)
    common = dict(episodes=cfg.eval.episodes, seed=cfg.eval.seed, replan_interval=run.replan_interval,
                  exclude_seeds=dataset.seeds, stop_on_success=not cfg.eval.full_episodes, env_kwargs=env_kwargs,
                  num_envs=cfg.eval.num_envs)
    sets = eval_instruction_sets(cfg)
    if run.per_phrasing or sets != ["train"]:
        by_set = {which: evaluate_suite(policy, run.tasks, instructions=which, **common) for which in sets}
        return by_set[sets[0]], by_set
    return evaluate(policy, cfg.env.id, **common), None


def instruction_set_results(by_set: dict) -> dict:
    """``results.json``'s ``instruction_sets``: per phrasing set, the average and each task's results."""
    return {which: {"success_rate": r["success_rate"], "tasks": r["tasks"]} for which, r in by_set.items()}


def print_results(results: dict) -> None:
    """A run's figures as its last lines: success over the held-out seeds, then per phrasing set and task
    (a suite, or several phrasings) or the subgoals reached, then the checkpoint."""
    first, last = results["eval_seeds"]
    print(f"success rate {results['success_rate']:.1%} over {results['episodes']} episodes (seeds {first}..{last})")
    if "instruction_sets" in results:  # a suite or several phrasings: success per task, for each phrasing set
        for which, entry in results["instruction_sets"].items():
            print(f"{which} phrasings: mean success {entry['success_rate']:.1%}")
            for name, task in entry["tasks"].items():
                print(f"  {name}: {task['success_rate']:.0%} (reached: {format_rates(task['subgoal_rates'])})")
    else:
        print(f"episodes reaching each subgoal: {format_rates(results['subgoal_rates'])}")
    print(f"checkpoint: {results['checkpoint']}")


def behaviour_cloning(cfg: DictConfig, run_dir: Path, dist: Distributed | None = None) -> dict | None:
    """Demos -> trained policy in ``run_dir`` (resuming its last checkpoint) -> held-out success.

    Writes ``results.json``, ``history.csv`` and ``training_curve.png`` in ``run_dir``; returns the
    results (``None`` on the ranks other than 0 of a torchrun job, which only train).
    """
    started = time.perf_counter()
    task = get_task(suite_tasks(cfg)[0])  # an unknown env fails here, naming the known ones
    train_cfg = train_config(cfg)
    dist = dist or Distributed()
    device = resolve_device(cfg.device, local_rank=dist.local_rank)
    torch.manual_seed(cfg.seed)  # the same on every rank: the same initial weights and global batches
    spec, dataset = load_demos(cfg, dist)
    data_done = time.perf_counter()

    policy = policy_from_config(
        cfg.model, cfg.compressor, action_dim=dataset.data[keys.ACTION_CHUNK_KEY].shape[-1],
        proprio_dim=dataset.data[keys.STATE_KEY].shape[-1], cameras=list(spec.cameras), camera_views=spec.camera_views,
        proprio=dataset.meta.get("proprio"), replan_interval=train_cfg.replan_interval,  # travels with the checkpoint
    )
    logger = make_logger(cfg.logger.backend, run_dir, exp_name=run_dir.name, project=cfg.logger.project) if dist.is_main else None
    env_kwargs = eval_env_kwargs(spec)
    evaluate = validation(cfg.env.id, suite_tasks(cfg), replan_interval=train_cfg.replan_interval, exclude_seeds=dataset.seeds,
                          env_kwargs=env_kwargs, num_envs=cfg.eval.num_envs)
    trainer = behaviour_cloning_trainer(policy, dataset, train_cfg, run_dir=run_dir, task=cfg.env.id, tasks=suite_tasks(cfg),
                                        seed=cfg.seed, logger=logger, evaluate=evaluate, curriculum=curriculum_config(cfg),
                                        augment=batch_augment(cfg), device=device, dist=dist)
    if dist.enabled:
        print(f"[crl.train] rank {dist.rank} of {dist.world_size} on {device}: global batch {train_cfg.batch_size} "
              f"({train_cfg.batch_size // dist.world_size} per process), lr {train_cfg.lr} (not scaled: the global batch "
              "is the one-process batch)", flush=True)
    trainer.maybe_resume()
    trainer.run()
    train_done = time.perf_counter()
    if not dist.is_main:
        return None
    if trainer.fsdp:  # rank 0 holds a shard: it evaluates the full weights of the final checkpoint
        policy = CompressorVLAPolicy.from_pretrained(trainer.last_checkpoint / "policy").to(device)
    else:  # what the in-training evaluations ran: the policy, or its moving average (train.ema_decay)
        policy = trainer.evaluation_policy()

    final, by_set = final_evaluation(policy, cfg, dataset, env_kwargs)
    suite = by_set is not None
    write_history_csv(trainer.history, run_dir / "history.csv")
    plot_history(trainer.history, run_dir / "training_curve.png")
    results = {
        "task": cfg.env.id, "instruction": task.instruction if not suite else dataset.instructions,
        "compressor": cfg.compressor.variant,
        "visual_tokens": policy.config.visual_tokens, "success_rate": final["success_rate"], "success": SUCCESS_REPORTED,
        "success_at_end": final["success_at_end"] if cfg.eval.full_episodes else None, "episodes": final["episodes"],
        "subgoal_rates": final["subgoal_rates"],
        "mean_episode_length": final["mean_episode_length"], "policy_latency_ms": final["policy_latency_ms"],
        "eval_seeds": [final["seeds"][0], final["seeds"][-1]], "num_demos": dataset.meta.get("num_demos", len(dataset.seeds)), "data_source": spec.source,
        "train_frames": dataset.data.shape[0], "steps": trainer.step, "device": str(device), "processes": dist.world_size,
        "strategy": train_cfg.strategy if dist.enabled else None, "runtime": runtime_settings(trainer),
        "wall_s": {"data": data_done - started, "train": train_done - data_done, "eval": time.perf_counter() - train_done,
                   "total": time.perf_counter() - started},
        "checkpoint": str(trainer.last_checkpoint / "policy"), "config": OmegaConf.to_container(cfg, resolve=True),
    }
    if suite:  # success per task, per phrasing, for each phrasing set (success_rate: the first set's average)
        results["instruction_sets"] = instruction_set_results(by_set)
    write_text_atomic(run_dir / "results.json", json.dumps(results, indent=2))
    logger.close()
    return results


def correct(cfg: DictConfig, run_dir: Path, correct_cfg, train_cfg: TrainConfig, dist: Distributed | None = None,
            started: float | None = None) -> dict | None:
    """``configs/correct.yaml``'s job: the BC stage where ``init`` is unset (in ``bc_dir``), then DAgger rounds
    in ``run_dir`` (resuming after the last completed round) -> held-out success. Writes ``results.json``,
    ``rounds.csv`` and ``correction_curve.png``; returns the results (``None`` on the ranks other than 0)."""
    from dataclasses import replace

    from crl.correction import DAgger, plot_rounds, write_rounds_csv

    started = time.perf_counter() if started is None else started
    dist = dist or Distributed()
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

    # each round's, on the validation seeds; a suite: the episodes split over its tasks, over its phrasings in turn
    validate = validation(cfg.env.id, tasks, replan_interval=RunSpec.from_config(cfg, chunk_size=policy.config.chunk_size).replan_interval,
                          exclude_seeds=dataset.seeds, env_kwargs=env_kwargs, num_envs=cfg.eval.num_envs, split_over_tasks=True)

    logger = make_logger(cfg.logger.backend, run_dir, exp_name=run_dir.name, project=cfg.logger.project) if dist.is_main else None
    dagger = DAgger(policy, dataset, correct_cfg, train_cfg, run_dir=run_dir, task=cfg.env.id, tasks=tasks if suite else None,
                    evaluate=lambda p, episodes: validate(p, episodes, cfg.train.eval_seed),
                    logger=logger, env_kwargs=env_kwargs, replay=cfg.replay, augment=batch_augment(cfg),
                    device=resolve_device(cfg.device, local_rank=dist.local_rank), dist=dist)
    dagger.maybe_resume()
    rounds = dagger.run()
    correct_done = time.perf_counter()
    if not dist.is_main:  # it collected its shares and trained; rank 0 evaluates and reports
        return None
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
        "bytes_per_row": dagger.bytes_per_row, "runtime": runtime_settings(dagger.trainer),
        "wall_s": {"bc": bc_done - started, "correct": correct_done - bc_done, "eval": time.perf_counter() - correct_done,
                   "total": time.perf_counter() - started},
        "checkpoint": str(dagger.trainer.last_checkpoint / "policy"), "config": OmegaConf.to_container(cfg, resolve=True),
    }
    if by_set is not None:  # success per task, per phrasing, for each phrasing set (success_rate: the first set's average)
        results["instruction_sets"] = instruction_set_results(by_set)
    write_text_atomic(run_dir / "results.json", json.dumps(results, indent=2))
    logger.close()
    return results
