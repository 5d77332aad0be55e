"""RunSpec: a run's task defaults settled once, from the registry and the user's overrides."""

import pytest

from crl.envs.tasks import get_task
from crl.run_spec import RunSpec, replan_interval_of


class TestRunSpec:
    def test_a_task_takes_its_registered_settings(self):
        run = RunSpec.resolve("PickCube", chunk_size=8)
        task = get_task("PickCube")
        assert run.tasks == ("PickCube",) and run.env_id == "PickCube-v1" and not run.suite and not run.per_phrasing
        assert (run.control_mode, run.cameras, run.proprio) == (task.control_mode, task.cameras, task.proprio)
        assert run.demo_source == "expert" and run.train_steps == 6000 and run.replan_interval is None
        assert run.max_episode_steps == task.max_episode_steps

    def test_the_users_settings_win(self):
        run = RunSpec.resolve("PickCube", env={"proprio": ["qpos"], "cameras": ["base_camera"], "control_mode": None},
                              demo_source="planner", train_steps=25, replan_interval=2, chunk_size=8)
        assert run.proprio == ("qpos",) and run.control_mode == "pd_ee_delta_pos"  # None keeps the task's
        assert run.demo_source == "planner" and run.train_steps == 25 and run.replan_interval == 2

    def test_a_suite_evaluates_per_task_and_phrasing_and_trains_for_its_longest_task(self):
        run = RunSpec.resolve("ColorSuite", tasks=["PickBlueCube", "StackRedOnYellow"])
        assert run.suite and run.per_phrasing and run.tasks == ("PickBlueCube", "StackRedOnYellow")
        assert run.train_steps == max(get_task(t).train_steps for t in run.tasks)

    def test_the_replan_interval_is_the_tasks_where_they_agree_and_the_chunk_allows(self):
        assert RunSpec.resolve("TwoRobotStackCube", chunk_size=8).replan_interval == 4
        assert RunSpec.resolve("TwoRobotStackCube", chunk_size=4).replan_interval is None  # shorter chunks run whole
        assert replan_interval_of(["TwoRobotStackCube", "PickCube"]) is None  # tasks that differ: whole chunks
        with pytest.raises(ValueError, match=r"replan_interval=9 must be in \[1, model.chunk_size=8\]"):
            RunSpec.resolve("PickCube", replan_interval=9, chunk_size=8)

    def test_unknown_names_are_refused_naming_the_known_ones(self):
        with pytest.raises((KeyError, ValueError), match="PickSphere"):
            RunSpec.resolve("PickSphere")
        with pytest.raises(ValueError, match="picks tasks of a suite"):
            RunSpec.resolve("PickCube", tasks=["PickCube"])
        with pytest.raises(ValueError, match="unknown task setting"):
            get_task("PickCube").with_overrides(fov=1.0)


class TestTheResolvedIntervalTravelsWithTheCheckpoint:
    def test_saved_and_loaded_and_never_a_reason_to_refuse_a_resume(self, tmp_path):
        from crl.modules import CompressorVLAPolicy
        from crl.modules.factory import load_config_group, policy_from_config

        policy = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), action_dim=8,
                                    proprio_dim=4, replan_interval=RunSpec.resolve("TwoRobotStackCube", chunk_size=8).replan_interval)
        loaded = CompressorVLAPolicy.from_pretrained(policy.save_pretrained(tmp_path / "policy"))
        assert loaded.config.replan_interval == 4
        other = policy_from_config(load_config_group("model", "cpu"), load_config_group("compressor", "stc_src"), action_dim=8,
                                   proprio_dim=4)
        assert other.config.replan_interval is None and loaded.config.differences(other.config) == []
