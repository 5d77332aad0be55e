"""scripts/bc.py end to end through Hydra, as a user runs it (+experiment=smoke)."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from crl.envs import get_task
from crl.modules import CompressorVLAPolicy

ROOT = Path(__file__).resolve().parents[2]


def bc(*overrides, timeout=600):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "bc.py"), *overrides], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


class TestBCScript:
    @pytest.mark.slow  # ~2 minutes: the script end to end twice; the loop's numbers are tests/test_golden.py's, in the fast tier
    def test_smoke_run_writes_a_loadable_checkpoint_and_resumes(self, smoke_cache, demo_root, tmp_path):
        run = tmp_path / "run"
        # wandb, offline; the final evaluation in two spawned processes, which end without leaking semaphores
        result = bc("env=PickCube", "+experiment=smoke", f"data.dir={demo_root}", f"checkpoint_dir={run}", "eval.num_envs=2")
        assert result.returncode == 0, result.stderr[-3000:]
        assert "resource_tracker" not in result.stderr, result.stderr[-3000:]
        last = result.stdout.strip().splitlines()[-3:]  # the run's end is readable: its figures are the last lines
        assert last[0].startswith("success rate") and last[1].startswith("episodes reaching each subgoal")
        assert last[2] == f"checkpoint: {run}/last/policy"
        # the in-training evaluation on the validation seeds, the final one on the test seeds
        assert "[crl.train] step 20: success" in result.stdout and "over 1 validation episodes (seeds 2000000..2000000)" in result.stdout
        assert "(seeds 1000000..1000001)" in last[0]
        assert list((run / "wandb").glob("offline-run-*/run-*.wandb")) and (run / "csv").is_dir()
        policy = CompressorVLAPolicy.from_pretrained(run / "last" / "policy")
        assert policy.config.action_dim == 4 and policy.config.proprio_dim == 20
        assert policy.config.proprio == ["qpos", "is_grasped", "tcp_pose", "goal_pos"]  # PickCube's: no qvel
        results = json.loads((run / "results.json").read_text())
        assert results["steps"] == 20 and results["episodes"] == 2 and 0 <= results["success_rate"] <= 1
        assert results["success"].startswith("success_rate: once per episode, at any step")
        assert {"is_grasped", "is_obj_placed", "success"} <= set(results["subgoal_rates"]) and results["data_source"] == "expert"
        assert (run / "training_curve.png").stat().st_size > 1000 and (run / "history.csv").is_file()

        again = bc("env=PickCube", "+experiment=smoke", f"data.dir={demo_root}", f"checkpoint_dir={run}", "logger.backend=csv",
                   "train.steps=25")
        assert again.returncode == 0, again.stderr[-3000:]
        assert "resumed" in again.stdout and "at step 20" in again.stdout
        assert json.loads((run / "results.json").read_text())["steps"] == 25

    @pytest.mark.slow  # ~3 minutes: the smoke run and its resume with a pretrained text encoder (a tiny BERT saved here)
    def test_smoke_run_with_a_pretrained_text_encoder_resumes(self, smoke_cache, demo_root, tmp_path):
        from tests.modules.test_text import save_tiny_bert

        bert = save_tiny_bert(tmp_path / "bert")
        run = tmp_path / "run"
        common = ("env=PickCube", "+experiment=smoke", f"data.dir={demo_root}", f"checkpoint_dir={run}", "logger.backend=csv",
                  f"model.text_encoder.pretrained={bert}")
        result = bc(*common, "eval.num_envs=2")  # the evaluation workers rebuild it from the checkpoint alone
        assert result.returncode == 0, result.stderr[-3000:]
        assert (run / "last" / "policy" / "text_tokenizer").is_dir()
        policy = CompressorVLAPolicy.from_pretrained(run / "last" / "policy")  # without the source directory's weights
        assert policy.model.text_encoder is not None and policy.config.text_encoder.hf_config["hidden_size"] == 32
        assert not torch.equal(policy.model.text_encoder.feature_std, torch.ones(32))  # fitted on the demos' instructions
        assert json.loads((run / "results.json").read_text())["episodes"] == 2
        again = bc(*common, "train.steps=25")
        assert again.returncode == 0, again.stderr[-3000:]
        assert "resumed" in again.stdout and "at step 20" in again.stdout

    @pytest.mark.slow  # ~4-5 minutes each: expert demos, training and evaluation of a two-arm task
    @pytest.mark.parametrize("task,subgoals", [("TwoRobotPickCube", {"is_left_grasped", "is_right_grasped", "is_obj_placed"}),
                                               ("TwoRobotStackCube", {"is_cubeA_on_cubeB", "cubeB_placed"})])
    def test_two_arm_smoke_run_and_evaluation(self, task, subgoals, tmp_path):
        """The same scripts, no task-specific code: expert demos of both arms, an 8-D policy, its evaluation."""
        run = tmp_path / "run"
        result = bc(f"env={task}", "+experiment=smoke", f"data.dir={tmp_path / 'data'}", f"checkpoint_dir={run}", "logger.backend=csv")
        assert result.returncode == 0, result.stderr[-3000:]
        results = json.loads((run / "results.json").read_text())
        assert results["data_source"] == "expert" and subgoals <= set(results["subgoal_rates"])
        policy = CompressorVLAPolicy.from_pretrained(run / "last" / "policy")
        assert policy.config.action_dim == 8
        out = tmp_path / "eval.json"
        evaluation = subprocess.run([sys.executable, str(ROOT / "scripts" / "rollout_eval.py"), f"checkpoint={run}", f"env={task}",
                                     "episodes=2", f"output={out}", "videos=1", "attention_steps=[0]"],
                                    capture_output=True, text=True, timeout=600, cwd=ROOT)
        assert evaluation.returncode == 0, evaluation.stderr[-3000:]
        report = json.loads(out.read_text())
        assert report["episodes"] == 2 and subgoals <= set(report["subgoal_rates"]) and len(report["videos"]) == 1
        # one DAgger round from it: the two-arm expert labels the states the policy reaches
        corrected = subprocess.run([sys.executable, str(ROOT / "scripts" / "correct.py"), f"env={task}", "+experiment=smoke",
                                    "logger.backend=csv", f"init={run}", f"data.dir={tmp_path / 'data'}",
                                    f"checkpoint_dir={tmp_path / 'correct'}", "correct.rounds=1", "correct.frames_per_round=24",
                                    "correct.steps_per_round=2", "correct.eval_episodes=0"],
                                   capture_output=True, text=True, timeout=600, cwd=ROOT)
        assert corrected.returncode == 0, corrected.stderr[-3000:]
        rounds = json.loads((tmp_path / "correct" / "results.json").read_text())
        assert rounds["correction_rows"] == 24 and rounds["rounds"][-1]["collected"] == 24

    @pytest.mark.slow  # ~7 minutes alone: two tasks' expert demos, training, evaluation on 2 phrasing sets, a correction round
    def test_suite_smoke_run_and_heldout_evaluation(self, tmp_path):
        """One policy on two colour tasks, every row with its own phrasing; evaluated per task, on training
        phrasings and held-out paraphrases; then rollout_eval.py with instructions=heldout; then correct.py on the suite."""
        run, tasks = tmp_path / "run", ["PickBlueCube", "StackRedOnYellow"]
        result = bc("env=ColorSuite", f"env.tasks=[{','.join(tasks)}]", "+experiment=smoke", "data.num_demos=2",
                    f"data.dir={tmp_path / 'data'}", f"checkpoint_dir={run}", "logger.backend=csv", timeout=900)
        assert result.returncode == 0, result.stderr[-3000:]
        results = json.loads((run / "results.json").read_text())
        assert results["task"] == "ColorSuite" and results["num_demos"] == 2
        assert len(results["instruction"]) == 4  # two training phrasings per task
        for which in ("train", "heldout"):
            entry = results["instruction_sets"][which]
            assert sorted(entry["tasks"]) == sorted(tasks)
            assert entry["tasks"]["PickBlueCube"]["episodes"] == 2 and "is_other_grasped" in entry["tasks"]["PickBlueCube"]["subgoal_rates"]
        heldout = results["instruction_sets"]["heldout"]["tasks"]["PickBlueCube"]["phrasings"]
        assert sorted(heldout) == sorted(get_task("PickBlueCube").heldout_instructions)
        assert "PickBlueCube_success" in (run / "history.csv").read_text()  # in-training evaluation per task
        out = tmp_path / "eval.json"
        evaluation = subprocess.run([sys.executable, str(ROOT / "scripts" / "rollout_eval.py"), f"checkpoint={run}",
                                     "env=PickBlueCube", "instructions=heldout", "episodes=2", f"output={out}", "videos=1",
                                     "attention_steps=[0]"], capture_output=True, text=True, timeout=600, cwd=ROOT)
        assert evaluation.returncode == 0, evaluation.stderr[-3000:]
        report = json.loads(out.read_text())
        assert report["episodes"] == 2 and report["instructions"] == "heldout"
        assert sorted(report["tasks"]["PickBlueCube"]["phrasings"]) == sorted(get_task("PickBlueCube").heldout_instructions)
        assert len(report["videos"]) == 1
        # the same suite corrected: every task's share of the round, rounds evaluated over the tasks, the final
        # evaluation per task and phrasing set as bc.py's
        corrected = subprocess.run([sys.executable, str(ROOT / "scripts" / "correct.py"), "env=ColorSuite", f"env.tasks=[{','.join(tasks)}]",
                                    "+experiment=smoke", "logger.backend=csv", f"init={run}", f"data.dir={tmp_path / 'data'}",
                                    "data.num_demos=2", f"checkpoint_dir={tmp_path / 'correct'}", "correct.rounds=1",
                                    "correct.frames_per_round=8", "correct.steps_per_round=2", "correct.eval_episodes=2"],
                                   capture_output=True, text=True, timeout=900, cwd=ROOT)
        assert corrected.returncode == 0, corrected.stderr[-3000:]
        results = json.loads((tmp_path / "correct" / "results.json").read_text())
        assert results["task"] == "ColorSuite" and results["correction_rows"] == 8 and len(results["instruction"]) == 4
        assert sorted(results["rounds"][-1]["subgoal_rates"]) == sorted(f"{t}_success" for t in tasks)  # one episode per task
        assert results["rounds"][-1]["eval_seeds"] == [2_000_000, 2_000_000]  # on the validation seeds, not the final evaluation's
        assert results["eval_seeds"][0] == 1_000_000
        assert sorted(results["instruction_sets"]["heldout"]["tasks"]) == sorted(tasks)

    @pytest.mark.slow  # a subprocess; TestCheckConfig refuses a subset in process
    def test_a_task_subset_of_a_suite_is_checked_before_any_work(self, tmp_path):
        result = bc("env=ColorSuite", "env.tasks=[PickBlueCube,PickCube]", "+experiment=smoke", f"checkpoint_dir={tmp_path}",
                    f"data.dir={tmp_path / 'data'}", timeout=120)
        assert result.returncode != 0 and "env.tasks=['PickBlueCube', 'PickCube']: expected some of ColorSuite's tasks" in result.stderr
        assert not (tmp_path / "data").exists()

    @pytest.mark.slow  # ~13 s; the in-process refusal of an unknown task: tests/envs/test_maniskill.py
    def test_an_unknown_env_through_the_script(self, tmp_path):
        """Hydra's own refusal, as a user meets it (the other bad values: TestCheckConfig, in-process)."""
        result = bc("+experiment=smoke", "env=PickSphere", f"checkpoint_dir={tmp_path}", f"data.dir={tmp_path / 'data'}", timeout=120)
        assert result.returncode != 0 and "Could not find 'env/PickSphere'" in result.stderr + result.stdout
        assert not (tmp_path / "data").exists()

    @pytest.mark.slow  # ~15 s; the in-process case covers the callback (TestCheckConfig)
    def test_a_checkpoint_dir_under_a_file_through_the_script(self, tmp_path):
        (tmp_path / "afile").write_text("x")
        result = bc("+experiment=smoke", f"checkpoint_dir={tmp_path / 'afile' / 'run'}", f"data.dir={tmp_path / 'data'}", timeout=120)
        assert result.returncode == 1 and f"{tmp_path}/afile is a file; expected a directory there" in result.stderr
        assert "Traceback" not in result.stderr and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]

    @pytest.mark.slow  # a subprocess; check_config refuses it in process (TestCheckConfig)
    def test_a_file_where_the_last_checkpoint_goes(self, tmp_path):
        (tmp_path / "last").write_text("not a checkpoint")
        result = bc("+experiment=smoke", f"checkpoint_dir={tmp_path}", f"data.dir={tmp_path / 'data'}", timeout=120)
        assert result.returncode != 0 and "last is a file, where the run keeps its last checkpoint" in result.stderr
        assert (tmp_path / "last").read_text() == "not a checkpoint" and not (tmp_path / "data").exists()
        assert sorted(p.name for p in tmp_path.iterdir()) == ["last"]  # refused before Hydra wrote its run directory

    def test_a_refused_value_writes_nothing(self, tmp_path):
        """Every check runs in the Hydra callback, before Hydra makes ``checkpoint_dir/hydra/``."""
        run = tmp_path / "run"
        result = bc("+experiment=smoke", "compressor.w=3", f"checkpoint_dir={run}", f"data.dir={tmp_path / 'data'}", timeout=120)
        assert result.returncode != 0 and "compressor.w=3: the window size must divide the patch grid 8x8" in result.stderr
        assert "Traceback" not in result.stderr and not run.exists() and not (tmp_path / "data").exists()


def compose_bc(*overrides, name="bc", hydra_config=False):
    """``configs/<name>.yaml`` with ``overrides``, composed as the script composes it (Hydra's compose API)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(name, overrides=list(overrides), return_hydra_config=hydra_config)


class TestColorpickExperiment:
    def test_is_the_measured_recipe(self, tmp_path):
        """``+experiment=colorpick`` trains what the ablation command of the scheduled rows measured
        (benchmarks/results/ablation-colorpick-128px-mpnet-dropout-qnorm-schedule.json;
        docs/experiments/2026-12-25-instruction-suite-record.md, "Language that generalises"): the same env, data, model,
        compressor and train settings but those that only keep or check."""
        import argparse

        from crl.pipeline import check_config
        from tests.conftest import load_benchmark

        ablation = load_benchmark("ablation")
        args = argparse.Namespace(suite="ColorSuite", tasks=["PickRedCube", "PickGreenCube", "PickBlueCube", "PickYellowCube"],
                                  demos=2400, steps=6000, episodes=25, train_eval_episodes=0, seed=0, data=tmp_path / "data",
                                  text_encoder="all-mpnet-base-v2")
        own, quick = ablation.row_overrides("stc_src", 16, 4, args, tmp_path / "row")
        measured = compose_bc(*own, "curriculum.first_steps_share=0.5", "curriculum.recolour_share=1.0", "curriculum.recolour_from=2000",
                              "model.vision.image_size=128", "train.random_shift=8", "curriculum.word_dropout=0.3", "train.keep_every=500",
                              "compressor.query_norm=true", "curriculum.first_steps_share=0.9", "curriculum.first_steps_until=instruction",
                              "curriculum.first_steps_after=0.5", "curriculum.instruction_check_at=2000", *quick)
        recipe = compose_bc("+experiment=colorpick")
        for section in ("model", "compressor"):
            assert recipe[section] == measured[section], section
        assert recipe.env.tasks == measured.env.tasks and recipe.data.num_demos == measured.data.num_demos
        assert recipe.eval.episodes == measured.eval.episodes and list(recipe.eval.instructions) == ["train", "heldout"]
        keeps_or_checks = {"keep_every", "instruction_check_at"}
        assert {k: v for k, v in recipe.train.items() if k not in keeps_or_checks} == \
            {k: v for k, v in measured.train.items() if k not in keeps_or_checks}
        # the rest of the config is valid (here without MPNet's wheels, which CI's set-up does not install)
        check_config(compose_bc("+experiment=colorpick", "model.text_encoder.pretrained=null", f"checkpoint_dir={tmp_path / 'run'}",
                                f"data.dir={tmp_path / 'data'}"))


class TestCheckConfig:
    """``check_config``, which scripts/bc.py runs before any demo is planned (the subprocess cases above
    show that it does): each bad value is refused with the key, the value and what was expected."""

    def test_a_file_where_the_last_checkpoint_goes_is_refused(self, tmp_path):
        from crl.pipeline import check_config

        (tmp_path / "last").write_text("not a checkpoint")
        with pytest.raises(NotADirectoryError, match="last is a file, where the run keeps its last checkpoint"):
            check_config(compose_bc("+experiment=smoke", f"checkpoint_dir={tmp_path}", f"data.dir={tmp_path / 'data'}"))
        assert (tmp_path / "last").read_text() == "not a checkpoint"

    @pytest.mark.parametrize(
        "override,message",
        [
            ("train.steps=-5", "steps=-5 must be positive"),
            ("data.demo_path=/nonexistent/demos.h5", "data.demo_path=/nonexistent/demos.h5 does not exist"),
            ("compressor.k=0", "compressor.k=0 must be >= 1"),
            ("compressor.w=3", "compressor.w=3: the window size must divide the patch grid 8x8"),
            ("env.num_envs=0", "env.num_envs=0: scripts/bc.py trains in one process and does not read it"),
            pytest.param("device=cuda", "device='cuda': no CUDA device is visible here", marks=pytest.mark.skipif(
                torch.cuda.is_available(), reason="a CUDA device is present: device=cuda is valid here")),
            ("device=tpu", "device='tpu' is not a device; expected cpu, cuda, cuda:N or auto"),
            ("train.precision=fp8", "train.precision='fp8'; expected one of ['fp32', 'bf16']"),
            ("optim.backbone_lr=-1", "optim.backbone_lr=-1 must be positive"),
            ("eval.episodes=0", "eval.episodes=0 must be >= 1"),
            ("logger.backend=tensorboard", "logger.backend='tensorboard'; expected 'wandb' or 'csv'"),
            ("train.eval_seed=1000001", "train.eval_seed=1000001 (validation: 1 episodes) overlaps eval.seed=1000000 (test: 2 episodes)"),
            ("eval.seed=8", "eval.seed=8 lies among the seeds the demos may use (0..8 for 4 demos); expected a seed >= 9"),
        ],
    )
    def test_bad_config_values(self, override, message, tmp_path):
        from crl.pipeline import check_config

        cfg = compose_bc("+experiment=smoke", override, f"checkpoint_dir={tmp_path}", f"data.dir={tmp_path / 'data'}")
        with pytest.raises((ValueError, FileNotFoundError), match=re.escape(message)):
            check_config(cfg, script="bc.py")
        assert not (tmp_path / "data").exists()

    @pytest.mark.parametrize(
        "overrides,message",
        [
            (["env=ColorSuite", "data.demo_path=/nonexistent/demos.h5"], "one trajectory file cannot be the demos of 6 tasks"),
            (["eval.instructions=[train,test]"], "eval.instructions=['train', 'test']; expected some of ['train', 'heldout']"),
            (["eval.instructions=heldout"], "PickCube-v1 has no held-out instructions"),
            (["env=ColorSuite", "env.tasks=[]"], "env.tasks=[]: expected some of ColorSuite's tasks"),
            (["curriculum.recolour_share=0.5"], "curriculum.recolour_share=0.5 permutes the colour suite's cube colours, but env=PickCube "
                                          "trains ['PickCube'], which are not colour-suite tasks"),
            (["env=ColorSuite", "curriculum.recolour_share=1.5"], "curriculum.recolour_share=1.5 must be in [0, 1]"),
            (["env=ColorSuite", "curriculum.recolour_share=1", "train.steps=100", "curriculum.recolour_from=100"],
             "curriculum.recolour_from=100 must be in [0, train.steps=100)"),
        ],
    )
    def test_bad_suite_settings(self, overrides, message, tmp_path):
        from crl.pipeline import check_config

        cfg = compose_bc("+experiment=smoke", *overrides, f"checkpoint_dir={tmp_path}", f"data.dir={tmp_path / 'data'}")
        with pytest.raises(ValueError, match=re.escape(message)):
            check_config(cfg, script="bc.py")
        assert not (tmp_path / "data").exists()

    def test_recolouring_is_built_for_the_colour_suite_only_when_asked(self):
        from crl.data.recolour import CubeRecolour
        from crl.pipeline import batch_augment

        assert batch_augment(compose_bc("env=ColorSuite")) is None and batch_augment(compose_bc("env=PickCube")) is None
        recolour = batch_augment(compose_bc("env=ColorSuite", "env.tasks=[PickRedCube,PickBlueCube]", "curriculum.recolour_share=0.5"))
        assert isinstance(recolour, CubeRecolour) and recolour.share == 0.5
        assert batch_augment(compose_bc("env=PickBlueCube", "curriculum.recolour_share=1", name="correct")) is not None

    def test_synonyms_are_chained_after_the_recolouring_and_never_a_held_out_word(self, monkeypatch):
        from crl.data.instructions import Chain, InstructionSynonyms
        from crl.data.recolour import CubeRecolour
        from crl.envs import tasks
        from crl.pipeline import batch_augment

        alone = batch_augment(compose_bc("env=ColorSuite", "curriculum.synonym_share=0.5"))
        assert isinstance(alone, InstructionSynonyms) and alone.share == 0.5
        both = batch_augment(compose_bc("env=ColorSuite", "curriculum.recolour_share=1", "curriculum.synonym_share=0.5"))
        assert isinstance(both, Chain) and [type(a) for a in both.augments] == [CubeRecolour, InstructionSynonyms]
        with pytest.raises(ValueError, match=r"curriculum.synonym_share=0.5 rewrites the colour suite's colour words, but env=PickCube"):
            batch_augment(compose_bc("env=PickCube", "curriculum.synonym_share=0.5"))
        with pytest.raises(ValueError, match=r"curriculum.synonym_share=2.0 must be in \[0, 1\]"):
            batch_augment(compose_bc("env=ColorSuite", "curriculum.synonym_share=2.0"))
        monkeypatch.setattr(tasks, "COLOR_TRAIN_SYNONYMS", {**tasks.COLOR_TRAIN_SYNONYMS, "red": ("scarlet", "crimson")})
        with pytest.raises(ValueError, match=r"training synonym\(s\) \['crimson'\] appear in PickRedCube's held-out phrasing"):
            batch_augment(compose_bc("env=ColorSuite", "env.tasks=[PickRedCube]", "curriculum.synonym_share=0.5"))

    def test_word_dropout_comes_last_and_keeps_every_colour_word(self):
        from crl.data.instructions import InstructionSynonyms, WordDropout
        from crl.data.recolour import CubeRecolour
        from crl.envs.tasks import COLOR_TRAIN_SYNONYMS, COLORS
        from crl.pipeline import batch_augment

        chain = batch_augment(compose_bc("env=ColorSuite", "curriculum.recolour_share=1", "curriculum.synonym_share=0.5", "curriculum.word_dropout=0.3"))
        assert [type(a) for a in chain.augments] == [CubeRecolour, InstructionSynonyms, WordDropout]
        dropout = chain.augments[-1]
        assert dropout.p == 0.3 and dropout.keep == {*COLORS, *(w for ws in COLOR_TRAIN_SYNONYMS.values() for w in ws)}
        assert isinstance(batch_augment(compose_bc("env=ColorSuite", "curriculum.word_dropout=0.3")), WordDropout)
        with pytest.raises(ValueError, match=r"curriculum.word_dropout=0.3 keeps only the colour suite's colour words for sure, but env=PickCube"):
            batch_augment(compose_bc("env=PickCube", "curriculum.word_dropout=0.3"))
        with pytest.raises(ValueError, match=r"curriculum.word_dropout=-0.1 must be in \[0, 1\]"):
            batch_augment(compose_bc("env=ColorSuite", "curriculum.word_dropout=-0.1"))

    def test_train_steps_default_to_the_tasks_recipe(self):
        from crl.envs import get_task
        from crl.pipeline import train_config

        assert compose_bc("env=PickCube").train.steps is None  # the config defers to the task registry
        assert train_config(compose_bc("env=PickCube")).steps == get_task("PickCube").train_steps == 6000
        assert train_config(compose_bc("env=StackCube")).steps == get_task("StackCube").train_steps == 10000
        assert train_config(compose_bc("env=TwoRobotStackCube")).steps == get_task("TwoRobotStackCube").train_steps == 10000
        assert train_config(compose_bc("env=StackCube", "train.steps=25")).steps == 25  # an explicit value wins
        assert train_config(compose_bc("env=ColorSuite")).steps == 6000  # a suite: its longest task's
        assert train_config(compose_bc("env=StackCube", name="correct")).steps == 10000  # correct.py's BC stage alike

    def test_replanning_defaults_to_the_tasks_recipe(self):
        from crl.pipeline import train_config
        from crl.run_spec import replan_interval_of

        assert train_config(compose_bc("env=PickCube")).replan_interval is None  # whole chunks
        assert train_config(compose_bc("env=TwoRobotStackCube")).replan_interval == 4
        assert train_config(compose_bc("env=TwoRobotStackCube", name="correct")).replan_interval == 4  # its collector too
        assert train_config(compose_bc("env=TwoRobotStackCube", "train.replan_interval=8")).replan_interval == 8
        assert replan_interval_of(["TwoRobotStackCube", "PickCube"]) is None  # tasks that differ: whole chunks
        assert replan_interval_of(["TwoRobotStackCube"]) == 4
        assert train_config(compose_bc("env=TwoRobotStackCube", "model.chunk_size=4")).replan_interval is None  # whole chunks
        with pytest.raises(ValueError, match=re.escape("train.replan_interval=9 must be in [1, model.chunk_size=8]")):
            train_config(compose_bc("env=PickCube", "train.replan_interval=9"))

    def test_demo_counts_default_to_each_tasks_own(self):
        from crl.pipeline import demo_spec, demo_specs

        assert compose_bc("env=PickCube").data.num_demos is None  # the config defers to the task registry
        assert demo_spec(compose_bc("env=PickCube")).num_demos == 400
        assert demo_spec(compose_bc("env=TwoRobotStackCube")).num_demos == 800  # its placing phase needs more
        assert [s.num_demos for s in demo_specs(compose_bc("env=ColorSuite"))] == [150] * 6  # each colour task's own
        assert [s.num_demos for s in demo_specs(compose_bc("env=ColorSuite", "data.num_demos=13"))] == [3] * 6  # N split, rounded up
        assert demo_spec(compose_bc("env=PickCube", "data.num_demos=7")).num_demos == 7
        with pytest.raises(ValueError, match=r"data.num_demos=0 must be >= 1"):  # 0 is a value, not "the task's own"
            demo_specs(compose_bc("env=ColorSuite", "data.num_demos=0"))
        with pytest.raises(ValueError, match=r"data.num_demos=0 must be >= 1"):
            demo_spec(compose_bc("env=PickCube", "data.num_demos=0"))

    @pytest.mark.parametrize("script", ["bc", "correct"])
    def test_a_checkpoint_dir_under_a_file_before_hydra_makes_its_run_dir(self, script, tmp_path):
        """The configs' Hydra callback, run as Hydra runs it before creating ``<checkpoint_dir>/hydra``."""
        from hydra.utils import instantiate

        (tmp_path / "afile").write_text("x")
        cfg = compose_bc(f"checkpoint_dir={tmp_path / 'afile' / 'run'}", name=script, hydra_config=True)
        callbacks = [instantiate(c) for c in cfg.hydra.callbacks.values()]
        with pytest.raises(SystemExit, match=re.escape(f"checkpoint_dir={tmp_path}/afile/run: {tmp_path}/afile is a file; "
                                                       "expected a directory")):
            for callback in callbacks:
                callback.on_run_start(config=cfg)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]
        for callback in callbacks:  # a path that can be made passes, and nothing is made by checking it
            callback.on_run_start(config=compose_bc(f"checkpoint_dir={tmp_path / 'new' / 'run'}", name=script, hydra_config=True))
        assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]

    def test_the_defaults_pass(self, tmp_path):
        from crl.pipeline import check_config

        for env in ("PickCube", "PushCube", "TwoRobotPickCube"):
            check_config(compose_bc(f"env={env}", f"checkpoint_dir={tmp_path}"), script="bc.py")
