"""crl.envs on the real ManiSkill CPU simulator (no mocks)."""

import gymnasium as gym
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from crl import keys
from crl.envs import TASKS, ManiSkillEnv, get_task, make_env
from crl.envs.tasks import PEG_HOLE_VIEW, PEG_INSERTION_VIEW
from crl.envs.vulkan import configure_vulkan

IMAGE = 32  # small frames keep the suite fast; the renderer's cost barely depends on size
#: every task but PickCube: 13-16 s a check (the same wrapper; tests/envs/test_color_cubes.py builds every colour scene)
SLOW_SPEC_CHECKS = set(TASKS) - {"PickCube"}


@pytest.fixture(scope="module")
def pick_cube():
    env = ManiSkillEnv("PickCube", image_size=IMAGE)
    yield env
    env.close()


def motion_planned_actions(seed: int) -> list[torch.Tensor]:
    """Joint-position actions of one successful motion-planned PickCube episode (ManiSkill's mplib solution)."""
    from mani_skill.examples.motionplanning.panda.solutions.pick_cube import solve

    class Record(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self.actions = []

        def step(self, action):
            self.actions.append(torch.as_tensor(action, dtype=torch.float32).reshape(-1))
            return self.env.step(action)

    configure_vulkan()
    raw = Record(gym.make("PickCube-v1", obs_mode="state", control_mode="pd_joint_pos", sim_backend="physx_cpu", render_backend="cpu"))
    result = solve(raw, seed=seed, debug=False, vis=False)
    raw.close()
    assert result != -1 and bool(result[-1]["success"]), "the motion planner failed on this seed"
    return raw.actions


class TestManiSkillEnv:
    @pytest.mark.parametrize("task", [pytest.param(t, marks=pytest.mark.slow) if t in SLOW_SPEC_CHECKS else t for t in sorted(TASKS)])
    def test_check_env_specs_rgb(self, task):
        env = ManiSkillEnv(task, image_size=IMAGE)
        try:
            check_env_specs(env, seed=0)
            spec = get_task(task)
            assert tuple(env.observation_spec[keys.IMAGE_KEY].keys()) == spec.cameras
            per_arm = {"pd_ee_delta_pos": 4, "pd_ee_delta_pose": 7}[spec.control_mode]  # xyz (+ rotation) + gripper
            assert env.action_spec.shape[-1] == per_arm * spec.num_agents
        finally:
            env.close()

    def test_rollout_contents(self, pick_cube):
        td = pick_cube.rollout(6, break_when_any_done=False)
        image = td["next", "observation", "image", "base_camera"]
        assert image.shape == (6, 3, IMAGE, IMAGE) and image.dtype == torch.uint8
        assert image.float().std() > 1.0  # a real rendered frame, not a blank one
        state = td["next", keys.STATE_KEY]
        assert state.shape == (6, 20) and torch.isfinite(state).all()  # qpos 9, is_grasped 1, tcp 7, goal 3 (no qvel)
        assert td[keys.INSTRUCTION_KEY][0] == "pick up the red cube and move it to the goal"
        assert td["next", keys.SUCCESS_KEY].dtype == torch.bool
        assert not td["next", keys.SUCCESS_KEY].any()  # random actions do not pick the cube in 6 steps

    def test_state_mode(self):
        env = ManiSkillEnv("PickCube", obs_mode="state")
        try:
            td = env.rollout(3)
            assert keys.IMAGE_KEY not in td.keys(True)
            assert td[keys.STATE_KEY].shape == (3, 42) and torch.isfinite(td[keys.STATE_KEY]).all()
        finally:
            env.close()
        with pytest.raises(RuntimeError, match=r"this ManiSkillEnv \(PickCube-v1\) is closed"):
            env.reset()
        with pytest.raises(RuntimeError, match="is closed"):
            env.step(td[0].set(keys.ACTION_KEY, torch.zeros(4)))

    def test_episode_limit(self):
        env = ManiSkillEnv("PickCube", obs_mode="state", max_episode_steps=7)
        try:
            td = env.rollout(50, break_when_any_done=True)
            assert td.shape == (7,)
            assert td["next", keys.TRUNCATED_KEY][-1].item() and not td["next", keys.DONE_KEY][:-1].any()
        finally:
            env.close()

    def test_episodes_take_several_instructions_in_turn(self):
        """``instruction=[a, b]``: episode e is told ``[a, b][e % 2]`` at every step (how correction collects
        a suite task under its phrasings, as its demos take them); one string stays every episode's."""
        a, b = get_task("PickBlueCube").phrasings("train")
        env = ManiSkillEnv("PickBlueCube", obs_mode="state", max_episode_steps=2, instruction=[a, b])
        try:
            assert env.task.instruction == a  # the spec's: the first episode's
            td = env.rollout(6, break_when_any_done=False)  # three episodes of 2 steps, reset in between
            assert td.shape == (6,) and td["next", keys.TRUNCATED_KEY].reshape(-1).tolist() == [False, True] * 3
            assert list(td[keys.INSTRUCTION_KEY]) == [a, a, b, b, a, a]
        finally:
            env.close()
        with pytest.raises(ValueError, match=r"instruction=\[\]: expected a string or a non-empty sequence of strings"):
            ManiSkillEnv("PickBlueCube", obs_mode="state", instruction=[])

    def test_ignore_terminations_runs_past_success(self):
        """ManiSkill's evaluation protocol: success does not end the episode; success_once stays counted."""
        from crl.experts import make_expert

        env = ManiSkillEnv("PickCube", obs_mode="state", ignore_terminations=True, max_episode_steps=60)
        try:
            env.set_seed(1000001)
            td, expert, success, done = env.reset(), make_expert("PickCube-v1"), [], []
            for _ in range(60):
                td = env.step(td.set(keys.ACTION_KEY, expert(env._env)))["next"]
                success.append(td[keys.SUCCESS_KEY].item())
                done.append(td[keys.DONE_KEY].item())
        finally:
            env.close()
        first = success.index(True)
        assert first < 50 and not any(done[:59]) and done[59]  # truncated at the limit only
        assert env.episode_flags["success"] and env.episode_flags["is_grasped"]

    def test_default_limits_are_the_baselines(self):
        assert get_task("PickCube").max_episode_steps == 100  # registered 50 is shorter than the demos
        assert get_task("StackCube").max_episode_steps == 100  # its expert's demos take ~45 steps
        assert get_task("PegInsertionSide").max_episode_steps == 150  # its expert: 72 steps on average, 105 at most of 5

    def test_same_seed_same_scene(self, pick_cube):
        pick_cube.set_seed(123)
        first = pick_cube.reset()
        pick_cube.rand_step()
        pick_cube.set_seed(123)
        again = pick_cube.reset()
        pick_cube.set_seed(124)
        other = pick_cube.reset()
        assert torch.equal(first[keys.STATE_KEY], again[keys.STATE_KEY])
        assert torch.equal(first["observation", "image", "base_camera"], again["observation", "image", "base_camera"])
        assert first[keys.EPISODE_SEED_KEY].item() == 123
        assert not torch.equal(first["observation", "image", "base_camera"], other["observation", "image", "base_camera"])
        pick_cube.rand_step()
        by_keyword = pick_cube.reset(seed=123)  # gymnasium's spelling: the same as set_seed(123), reset()
        assert by_keyword[keys.EPISODE_SEED_KEY].item() == 123 and torch.equal(first[keys.STATE_KEY], by_keyword[keys.STATE_KEY])

    def test_replayed_demo_succeeds(self):
        seed = 3
        actions = motion_planned_actions(seed)
        env = ManiSkillEnv("PickCube", image_size=IMAGE, control_mode="pd_joint_pos", max_episode_steps=len(actions) + 5)
        try:
            env.set_seed(seed)
            td = env.reset()
            success = []
            for action in actions:
                td = env.step(td.set(keys.ACTION_KEY, action))
                success.append(td["next", keys.SUCCESS_KEY].item())
                td = td["next"]
            assert any(success), "replaying the motion-planned actions in the crl env did not reach success"
            assert not success[0]
            # the subgoals the demo passed through, each seen at some step
            assert {k: env.episode_flags[k] for k in ("is_grasped", "is_obj_placed", "success")} == dict.fromkeys(
                ("is_grasped", "is_obj_placed", "success"), True)
            env.reset()
            assert env.episode_flags == {}
        finally:
            env.close()

    def test_bimanual_action_layout(self):
        env = ManiSkillEnv("TwoRobotPickCube", image_size=IMAGE)
        try:
            assert env.action_layout == {"panda-0": slice(0, 4), "panda-1": slice(4, 8)}
            td = env.rollout(2)
            assert td[keys.ACTION_KEY].shape == (2, 8)
            assert td[keys.STATE_KEY].shape[-1] == 2 * 9 + 2 * 7 + 3  # qpos per arm, both TCP poses, the goal
        finally:
            env.close()


def red_pixels(image: torch.Tensor) -> int:
    r, g, b = image.int()
    return int(((r > 120) & (g < 60) & (b < 60)).sum())


def reset_in_both_views(task: str, seed: int):
    """``(name, env, reset tensordict)`` in crl's registered view ("crl") and ManiSkill's own camera
    ("maniskill"), each env closed once the caller is done with it."""
    for name, views in (("crl", None), ("maniskill", {"base_camera": {}})):
        env = ManiSkillEnv(task, image_size=64, camera_views=views)
        try:
            env.set_seed(seed)
            yield name, env, env.reset()
        finally:
            env.close()


class TestCameraViews:
    def test_pick_cube_view_shows_the_cube_larger(self):
        """The registered PickCube view (narrower, aimed at the spawn area) against ManiSkill's own camera."""
        sizes = {name: red_pixels(td["observation", "image", "base_camera"]) for name, _, td in reset_in_both_views("PickCube", 5)}
        assert sizes["maniskill"] > 0 and sizes["crl"] > 3 * sizes["maniskill"], sizes

    def test_stack_cube_view_shows_both_cubes_larger(self):
        """StackCube's registered view is PickCube's; its green cube is the small one in ManiSkill's."""
        def green_pixels(image):
            r, g, b = image.int().unbind(0)
            return int(((g > 120) & (r < 80) & (b < 80)).sum())

        sizes = {}
        for name, env, td in reset_in_both_views("StackCube", 1000000):
            image = td["observation", "image", "base_camera"]
            sizes[name] = (red_pixels(image), green_pixels(image))
            assert env.state_layout == [("agent", "qpos"), ("extra", "tcp_pose")] or name == "maniskill"
        assert all(crl > 1.5 * ms > 0 for crl, ms in zip(sizes["crl"], sizes["maniskill"])), sizes

    def test_push_cube_view_sees_the_cube_the_gripper_hid(self):
        """PushCube's view from the front: on seed 1,000,000 the gripper hides the blue cube from above."""
        def blue_pixels(image):
            r, g, b = image.int().unbind(0)
            return int(((b > r + 40) & (b > g + 40)).sum())

        sizes = {}
        for name, env, td in reset_in_both_views("PushCube", 1000000):
            sizes[name] = blue_pixels(td["observation", "image", "base_camera"])
            assert env.state_layout == [("agent", "qpos"), ("extra", "tcp_pose")] or name == "maniskill"
        assert sizes["crl"] > 2 * sizes["maniskill"] and sizes["crl"] >= 30, sizes

    def test_two_robot_pick_cube_sees_the_cube_and_is_told_the_goal(self):
        """ManiSkill hides TwoRobotPickCube's goal from cameras and rgb observations; crl's task observes it."""
        sizes = {}
        for name, env, td in reset_in_both_views("TwoRobotPickCube", 1000000):
            sizes[name] = red_pixels(td["observation", "image", "base_camera"])
            goal = env._env.unwrapped.goal_site.pose.p[0]
            assert env.state_layout[-1] == ("extra", "goal_pos")
            assert torch.allclose(td[keys.STATE_KEY][-3:], goal)
        assert sizes["crl"] > 3 * max(sizes["maniskill"], 1), sizes

    @pytest.mark.slow  # a scene built and rendered twice
    def test_a_camera_the_scene_lacks_is_added_static_in_the_tasks_own_scene(self):
        """PegInsertionSide's ``hole_camera`` (``TaskSpec.added_cameras``): rendered where ``cameras`` names it, aimed at
        the box (the box's colour covers several times more of its frame than of the base camera's), while the scene,
        its state, the base camera's frame and the spec's id are those of ManiSkill's own registered class."""
        from mani_skill.utils.registration import REGISTERED_ENVS

        def box_pixels(image):
            r, g, b = image.int().unbind(0)
            return int(((g > 0.75 * r) & (r > 100) & (b < 0.8 * g)).sum())  # the box's tan, not the table's orange

        added = ManiSkillEnv("PegInsertionSide", image_size=64, cameras=["base_camera", "hole_camera"])
        plain = ManiSkillEnv("PegInsertionSide", image_size=64)  # for its make kwargs: the base camera's view alone
        registered = gym.make("PegInsertionSide-v1", **plain._make_kwargs)  # ManiSkill's class, no camera added
        try:
            assert type(registered.unwrapped) is REGISTERED_ENVS["PegInsertionSide-v1"].cls
            assert added.task.camera_views == {**PEG_INSERTION_VIEW, **PEG_HOLE_VIEW}
            assert added._env.spec.id == "PegInsertionSide-v1" and set(added._env.unwrapped._sensors) == {"base_camera", "hole_camera"}
            added.set_seed(1000001)
            td = added.reset()
            registered.reset(seed=0)  # as ManiSkillEnv's construction does
            obs, _ = registered.reset(seed=1000001)
            assert torch.equal(td[(*keys.IMAGE_KEY, "base_camera")], obs["sensor_data"]["base_camera"]["rgb"][0].permute(2, 0, 1))
            states = [env.unwrapped.get_state_dict() for env in (added._env, registered)]
            assert all(torch.equal(states[0][k][n], states[1][k][n]) for k in states[1] for n in states[1][k])
            hole, front = box_pixels(td[(*keys.IMAGE_KEY, "hole_camera")]), box_pixels(td[(*keys.IMAGE_KEY, "base_camera")])
            assert hole > 4 * front > 0, (hole, front)
        finally:
            added.close()
            plain.close()
            registered.close()

    def test_an_added_camera_needs_its_whole_view(self):
        with pytest.raises(ValueError, match=r"added_cameras\['side'\]=\{'fov': 1.0\} must give \['fov', 'eye', 'target'\]"):
            get_task("PickCube", added_cameras={"side": {"fov": 1.0}})
        with pytest.raises(ValueError, match=r"camera 'side' is none of the cameras PickCubeEnv mounts \(\['base_camera'\]\); "
                                             r"to add it as a static camera its view needs \['fov', 'eye', 'target'\], it lacks \['fov'\]"):
            ManiSkillEnv("PickCube", image_size=IMAGE, cameras=["base_camera", "side"],
                         camera_views={"side": {"eye": [0.5, 0.0, 0.3], "target": [0.0, 0.0, 0.0]}})
        re_aimed = get_task("PegInsertionSide", cameras=["hole_camera"], camera_views={"hole_camera": {"fov": 0.9}})
        assert re_aimed.camera_views == {"hole_camera": {**PEG_HOLE_VIEW["hole_camera"], "fov": 0.9}}  # the fields given change

    def test_views_are_canonical(self):
        views = get_task("PickCube", camera_views={"base_camera": {"fov": 1, "eye": [0, 0, 1], "target": (0, 0, 0)}}).camera_views
        assert views == {"base_camera": {"fov": 1.0, "eye": [0.0, 0.0, 1.0], "target": [0.0, 0.0, 0.0]}}
        assert get_task("PickCube", cameras=["base_camera"]).camera_views == get_task("PickCube").camera_views

    @pytest.mark.parametrize("views, message", [
        ({"hand_camera": {"fov": 1.0}}, r"names camera 'hand_camera'; the task renders \['base_camera'\]"),
        ({"base_camera": {"eye": [0, 0, 1]}}, "needs both eye and target"),
        ({"base_camera": {"fov": 4.0}}, r"fov=4.0 must be in \(0, pi\)"),
        ({"base_camera": {"zoom": 2}}, r"unknown field\(s\) \['zoom'\]"),
        ({"base_camera": {"eye": [0, 1], "target": [0, 0, 0]}}, r"eye=\[0, 1\] must be 3 numbers"),
    ])
    def test_bad_views(self, views, message):
        with pytest.raises(ValueError, match=message):
            ManiSkillEnv("PickCube", image_size=IMAGE, camera_views=views)


class TestProprio:
    def test_named_entries_make_the_state(self):
        env = ManiSkillEnv("PickCube", image_size=IMAGE, proprio=["goal_pos", "qpos"])
        try:
            env.set_seed(3)
            state = env.reset()[keys.STATE_KEY]
            raw = env._env.unwrapped.get_obs()  # ManiSkill's own observation of the same scene
            expected = torch.cat([raw["agent"]["qpos"][0], raw["extra"]["goal_pos"][0]])  # ManiSkill's order, not the list's
            assert env.observation_spec[keys.STATE_KEY].shape == (12,)
            assert torch.equal(state, expected.float())
            assert env.state_layout == [("agent", "qpos"), ("extra", "goal_pos")] and len(env.full_state_layout) == 5
        finally:
            env.close()

    def test_unknown_entry_names_the_observed_ones(self):
        with pytest.raises(ValueError, match=r"unknown state entr.*\['qvelo'\].*'qpos', 'qvel', 'is_grasped', 'tcp_pose', 'goal_pos'"):
            ManiSkillEnv("PickCube", image_size=IMAGE, proprio=["qpos", "qvelo"])

    def test_a_string_is_not_a_list(self):
        with pytest.raises(ValueError, match="proprio='qpos' must be a list"):
            get_task("PickCube", proprio="qpos")


class TestBadInput:
    def test_unknown_task_lists_known(self):
        with pytest.raises(ValueError, match=r"unknown task 'PickSphere'.*PegInsertionSide.*PickCube"):
            ManiSkillEnv("PickSphere")

    def test_unknown_camera(self):
        with pytest.raises(ValueError, match=r"unknown camera\(s\) \['hand_camera'\].*renders \['base_camera'\]"):
            ManiSkillEnv("PickCube", image_size=IMAGE, cameras=["hand_camera"])

    def test_unknown_task_setting(self):
        with pytest.raises(ValueError, match="unknown task setting"):
            get_task("PickCube", episode_len=3)

    def test_bad_obs_mode(self):
        with pytest.raises(ValueError, match="obs_mode='depth'"):
            ManiSkillEnv("PickCube", obs_mode="depth")

    def test_action_wrong_shape(self, pick_cube):
        td = pick_cube.reset()
        with pytest.raises(ValueError, match=r"action has shape \(7,\); expected \(4,\)"):
            pick_cube.step(td.set(keys.ACTION_KEY, torch.zeros(7)))

    def test_action_nan(self, pick_cube):
        td = pick_cube.reset()
        action = torch.zeros(4)
        action[2] = float("nan")
        with pytest.raises(ValueError, match=r"non-finite values at indices \[2\]"):
            pick_cube.step(td.set(keys.ACTION_KEY, action))

    def test_bad_num_envs(self):
        with pytest.raises(ValueError, match="num_envs=0"):
            make_env("PickCube", num_envs=0)


class TestParallel:
    @pytest.mark.slow  # 1 min: two spawned simulators; the multi-process evaluation test runs two in the fast tier
    def test_two_workers_step_and_reset(self):
        env = make_env("PickCube", num_envs=2, image_size=IMAGE)
        try:
            env.set_seed(0)
            td = env.reset()
            assert td.batch_size == (2,)
            seeds = td[keys.EPISODE_SEED_KEY].flatten().tolist()
            assert seeds[0] == 0 and seeds[1] != 0  # TorchRL derives the second worker's seed from the first
            assert not torch.equal(td["observation", "image", "base_camera"][0], td["observation", "image", "base_camera"][1])
            out = env.rollout(3, break_when_any_done=False)
            assert out["next", "observation", "image", "base_camera"].shape == (2, 3, 3, IMAGE, IMAGE)
            assert list(out[keys.INSTRUCTION_KEY][0]) == [get_task("PickCube").instruction] * 3
            env.set_seed(0)
            assert env.reset()[keys.EPISODE_SEED_KEY].flatten().tolist() == seeds
        finally:
            env.close()
