"""The colour suite's tasks: only the instruction names the cube, success only for the named one."""

import pytest
import torch

from crl import keys
from crl.envs import ManiSkillEnv, get_task
from crl.envs.tasks import COLORS, SUITES, TASKS, color_tasks, get_suite
from crl.experts import make_expert

SUITE = SUITES["ColorSuite"]


def _pose(base, cube, xyz):
    from mani_skill.utils.structs.pose import Pose

    cube.set_pose(Pose.create_from_pq(torch.tensor([xyz], dtype=torch.float32)))


@pytest.fixture(scope="module")
def pick_blue():
    env = ManiSkillEnv("PickBlueCube", obs_mode="state")
    yield env
    env.close()


@pytest.fixture(scope="module")
def stack_red_on_yellow():
    env = ManiSkillEnv("StackRedOnYellow", obs_mode="state")
    yield env
    env.close()


class TestRegistry:
    def test_suite_lists_every_colour_task(self):
        assert SUITE == tuple(color_tasks())
        assert [n for n in SUITE if n.startswith("Pick")] == [f"Pick{c.title()}Cube" for c in COLORS]
        assert get_suite("ColorSuite") == SUITE and get_suite("PickCube") == ("PickCube",)
        with pytest.raises(ValueError, match="unknown task 'NoSuite'.*suites: \\['ColorSuite'\\]"):
            get_suite("NoSuite")

    def test_heldout_phrasings_are_disjoint_from_training_ones(self):
        training = {text for task in TASKS.values() for text in task.instructions}
        for name in SUITE:
            task = get_task(name)
            assert len(task.instructions) >= 2 and len(task.heldout_instructions) >= 2
            assert not set(task.heldout_instructions) & training, name
            assert task.phrasings("heldout") == task.heldout_instructions
        with pytest.raises(ValueError, match="PickCube-v1 has no held-out instructions"):
            get_task("PickCube").phrasings("heldout")
        with pytest.raises(ValueError, match="instructions='test'; expected one of"):
            get_task("PickCube").phrasings("test")

    def test_every_task_shares_one_layout(self):
        specs = [get_task(n) for n in SUITE]
        for field in ("proprio", "cameras", "camera_views", "control_mode", "robot_uids"):
            assert len({repr(getattr(s, field)) for s in specs}) == 1, field


class TestScene:
    def test_every_cube_is_shown_apart_and_a_seed_is_one_scene_under_every_instruction(self, pick_blue, stack_red_on_yellow):
        def layout(env, seed):
            env.set_seed(seed)
            env.reset()
            return {c: cube.pose.raw_pose[0].clone() for c, cube in env._env.unwrapped.cubes.items()}

        scenes = [layout(pick_blue, seed) for seed in range(8)]
        for scene in scenes:
            assert sorted(scene) == sorted(COLORS) and all(float(p[2]) > 0 for p in scene.values())
            assert torch.pdist(torch.stack([p[:2] for p in scene.values()])).min() >= 0.07 - 1e-4
        assert len({tuple(scene["blue"][:2].tolist()) for scene in scenes}) == 8  # seeds differ
        for seed in (0, 3):  # the same seed: the same scene whichever task (so demos of the suite pair up)
            other = layout(stack_red_on_yellow, seed)
            assert all(torch.allclose(scenes[seed][c], other[c]) for c in COLORS), seed

    def test_pick_success_only_for_the_named_cube(self, pick_blue):
        base = pick_blue._env.unwrapped
        pick_blue.set_seed(0)
        pick_blue.reset()
        goal = base.goal_site.pose.p[0].tolist()
        other = "green"
        _pose(base, base.cubes[other], goal)
        info = base.evaluate()
        assert not bool(info["is_obj_placed"]) and not bool(info["success"])
        _pose(base, base.cubes["blue"], goal)
        assert bool(base.evaluate()["is_obj_placed"])

    def test_stack_success_only_for_the_named_pair(self, stack_red_on_yellow):
        base = stack_red_on_yellow._env.unwrapped
        stack_red_on_yellow.set_seed(0)
        stack_red_on_yellow.reset()
        other = "blue"
        yellow = base.cubes["yellow"].pose.p[0].tolist()
        _pose(base, base.cubes[other], [yellow[0], yellow[1], yellow[2] + 0.04])  # the wrong cube on the base
        assert not bool(base.evaluate()["is_cubeA_on_cubeB"])
        _pose(base, base.cubes[other], [0.0, 0.3, 0.02])
        _pose(base, base.cubes["red"], [yellow[0], yellow[1], yellow[2] + 0.04])
        assert bool(base.evaluate()["is_cubeA_on_cubeB"])

    def test_goal_pos_is_observed_in_both_families(self, pick_blue, stack_red_on_yellow):
        for env in (pick_blue, stack_red_on_yellow):
            base = env._env.unwrapped
            assert base._get_obs_extra(base.evaluate())["goal_pos"].shape == (1, 3)


class TestExperts:
    @pytest.mark.parametrize("name", [n if n in ("PickBlueCube", "StackRedOnYellow") else pytest.param(n, marks=pytest.mark.slow)
                                      for n in SUITE])
    def test_expert_solves_the_named_task(self, name):
        task = get_task(name)
        env, expert = ManiSkillEnv(name, obs_mode="state"), make_expert(task.env_id)
        try:
            for seed in (1_000_000, 1_000_001):
                env.set_seed(seed)
                td, done = env.reset(), False
                for _ in range(task.max_episode_steps):
                    td = env.step(td.set(keys.ACTION_KEY, expert(env._env).float()))["next"]
                    if td[keys.SUCCESS_KEY].item():
                        done = True
                        break
                assert done, f"{name} expert failed on seed {seed}"
                assert not bool(env._env.unwrapped.evaluate()["is_other_grasped"])
        finally:
            env.close()


def test_every_task_and_suite_has_its_env_config():
    """`env=<Name>` composes for every registered task and suite, naming itself, with the shared fields."""
    from pathlib import Path

    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    root = Path(__file__).resolve().parents[2] / "configs"
    shared = set(OmegaConf.load(root / "env" / "task.yaml"))
    with initialize_config_dir(str(root), version_base="1.3"):
        for name in [*TASKS, *SUITES]:
            env = compose("bc", [f"env={name}"]).env
            assert env.id == name and set(env) == shared, name
