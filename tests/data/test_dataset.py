"""Demos from ManiSkill's motion planner (converted) or crl's expert, rendered into a cached TensorDict dataset."""

import json
from contextlib import contextmanager

import h5py
import pytest
import torch
from tensordict import TensorDict

from crl import keys
from crl.data.dataset import META_FILE, DemoDataset, DemoDatasetSpec, build_demo_dataset, find_larger_cache, load_demo_dataset
from tests.conftest import SMOKE_DEMOS

PLANNER_DEMOS = {**SMOKE_DEMOS, "source": "planner"}  # SMOKE_DEMOS's PickCube takes its expert's demos by default


def replay_success(env, seed: int, actions: torch.Tensor) -> list[bool]:
    """Recorded ``actions`` replayed in a crl ``env`` from the scene of ``seed``: success after each step."""
    env.set_seed(seed)
    td = env.reset()
    success = []
    for action in actions:
        td = env.step(td.set(keys.ACTION_KEY, action))["next"]
        success.append(td[keys.SUCCESS_KEY].item())
    return success


@pytest.fixture(scope="module")
def planner_cache(demo_root):
    """ManiSkill's motion-planned demos, converted to the control mode and rendered (~80 s: slow tier only)."""
    return build_demo_dataset(DemoDatasetSpec(**PLANNER_DEMOS), demo_root)


@pytest.fixture(scope="module")
def cache(smoke_cache):
    """The 4-demo cache the smoke runs build anyway (PickCube's expert demos): what every cache does is
    tested on it; what only the motion planner's path does is in ``TestPlannerDemos`` (slow tier)."""
    assert DemoDatasetSpec(**SMOKE_DEMOS).source == "expert"  # PickCube's default source
    return smoke_cache


class TestCommittedSmokeCache:
    @pytest.mark.slow  # ~45 s: the four expert demos built and rendered again
    def test_a_fresh_build_makes_the_committed_cache(self, tmp_path):
        """tests/fixtures/demos holds the smoke cache the fast tier trains on; it must be what crl builds today."""
        from tests.conftest import FIXTURE_DEMOS

        fresh = build_demo_dataset(DemoDatasetSpec(**SMOKE_DEMOS), tmp_path)
        committed = FIXTURE_DEMOS / fresh.name
        assert committed.is_dir(), f"the committed smoke cache is named {sorted(p.name for p in FIXTURE_DEMOS.iterdir())}, a build {fresh.name}"
        a, b = (load_demo_dataset(path, chunk_size=8) for path in (fresh, committed))
        assert a.seeds == b.seeds and a.instructions == b.instructions
        for key in a.data.keys(True, True):
            assert torch.equal(a.data[key], b.data[key]), key


class TestBuildDemoDataset:
    def test_requested_number_of_successful_demos(self, cache):
        meta = json.loads((cache / META_FILE).read_text())
        assert len(meta["seeds"]) == len(set(meta["seeds"])) == 4
        with h5py.File(cache / "trajectories.h5") as f:
            assert all(bool(f[k]["success"][-1]) for k in f)  # every recorded demo ends in success
            assert f["traj_0"]["actions"].shape[-1] == 4  # pd_ee_delta_pos

    def test_frames_are_rendered_images_and_finite_state(self, cache):
        ds = load_demo_dataset(cache, chunk_size=8)
        images = ds.data[(*keys.IMAGE_KEY, "base_camera")]
        assert images.dtype == torch.uint8 and images.shape[1:] == (3, 64, 64)
        assert images.float().std() > 5  # a scene, not a blank frame
        assert torch.isfinite(ds.data[keys.STATE_KEY]).all() and ds.data[keys.STATE_KEY].shape[-1] == 29
        assert ds.data["step"].remainder(8).eq(0).all()  # frame_stride=8
        assert ds.instruction == "pick up the red cube and move it to the goal"

    def test_chunks_and_pad_masks_at_episode_ends(self, cache):
        from tensordict import TensorDict

        ds = load_demo_dataset(cache, chunk_size=8)
        episodes = TensorDict.load_memmap(cache / "episodes")
        checked_end = False
        for row in range(ds.data.shape[0]):
            e, t = int(ds.data["episode"][row]), int(ds.data["step"][row])
            length = int(episodes["length"][e])
            actions = episodes[keys.ACTION_KEY][e, :length]
            expected_pad = torch.arange(t, t + 8) >= length
            assert torch.equal(ds.data[keys.ACTION_IS_PAD_KEY][row], expected_pad)
            expected = actions[torch.arange(t, t + 8).clamp_max(length - 1)]  # pads repeat the last action
            assert torch.equal(ds.data[keys.ACTION_CHUNK_KEY][row], expected)
            checked_end |= bool(expected_pad.any())
        assert checked_end, "no frame near an episode end was checked"

    @pytest.mark.slow  # 30-80 s: simulator replays or another build
    def test_demo_frames_are_what_the_env_shows(self, cache):
        """Frames rendered from recorded states equal the live env's at the demo's seed (same camera and view)."""
        from crl.envs import ManiSkillEnv

        ds = load_demo_dataset(cache, chunk_size=8)  # every entry the cache holds
        env = ManiSkillEnv("PickCube", image_size=64, proprio=["qpos", "qvel", "is_grasped", "tcp_pose", "goal_pos"])
        try:
            for episode, seed in enumerate(ds.seeds[:2]):
                first = ds.data[(ds.data["episode"] == episode).nonzero()[0, 0]]
                env.set_seed(seed)
                live = env.reset()
                assert torch.equal(live[(*keys.IMAGE_KEY, "base_camera")], first[(*keys.IMAGE_KEY, "base_camera")])
                # all but is_grasped (index 18, after qpos and qvel): contact flags are stale until the first
                # physics step after a reset, in the replayed demo and the live env alike (noted in #4)
                keep = torch.arange(29) != 18
                assert torch.allclose(live[keys.STATE_KEY][keep], first[keys.STATE_KEY][keep], atol=1e-5)
        finally:
            env.close()

    def test_proprio_selects_cached_state_entries(self, cache):
        full = load_demo_dataset(cache, chunk_size=8)
        part = load_demo_dataset(cache, chunk_size=8, proprio=["tcp_pose", "qpos"])
        columns = [*range(9), *range(19, 26)]  # qpos 0:9, qvel 9:18, is_grasped 18, tcp_pose 19:26, goal_pos 26:29
        assert torch.equal(part.data[keys.STATE_KEY], full.data[keys.STATE_KEY][:, columns])
        assert torch.allclose(part.stats["state_mean"], full.stats["state_mean"][columns])
        assert part.meta["proprio"] == ["qpos", "tcp_pose"]
        assert full.meta["proprio"] == ["qpos", "qvel", "is_grasped", "tcp_pose", "goal_pos"]
        with pytest.raises(ValueError, match=r"\['qvelo'\]"):
            load_demo_dataset(cache, chunk_size=8, proprio=["qvelo"])

    def test_cache_without_a_state_layout_refuses_a_selection(self, cache, tmp_path):
        import shutil

        old = tmp_path / cache.name
        shutil.copytree(cache, old)
        meta = json.loads((old / META_FILE).read_text())
        del meta["state_layout"]  # as caches written before per-entry selection
        (old / META_FILE).write_text(json.dumps(meta))
        assert load_demo_dataset(old, chunk_size=8).data[keys.STATE_KEY].shape[-1] == 29  # everything still loads
        with pytest.raises(ValueError, match="predates per-entry proprio selection"):
            load_demo_dataset(old, chunk_size=8, proprio=["qpos"])

    def test_statistics(self, cache):
        ds = load_demo_dataset(cache, chunk_size=4)
        assert ds.stats["action_mean"].shape == (4,) and (ds.stats["action_std"] > 0).all()
        assert ds.stats["state_mean"].shape == (29,)

    def test_second_build_reuses_the_cache(self, cache, demo_root, capsys):
        assert build_demo_dataset(DemoDatasetSpec(**SMOKE_DEMOS), demo_root) == cache
        assert "reusing demo cache" in capsys.readouterr().out

    def test_a_larger_cache_serves_fewer_demos(self, cache, demo_root, capsys):
        fewer = DemoDatasetSpec(**{**SMOKE_DEMOS, "num_demos": 2})
        assert build_demo_dataset(fewer, demo_root) == cache  # nothing planned: the 4-demo cache's first 2
        assert "reusing the first 2 demos" in capsys.readouterr().out
        full = load_demo_dataset(cache, chunk_size=8)
        part = load_demo_dataset(cache, chunk_size=8, num_demos=2)
        assert part.seeds == full.seeds[:2] and part.data["episode"].unique().tolist() == [0, 1]
        kept = full.data["episode"] < 2
        assert torch.equal(part.data[keys.ACTION_CHUNK_KEY], full.data[keys.ACTION_CHUNK_KEY][kept])
        assert torch.allclose(part.stats["state_mean"], full.data[keys.STATE_KEY][kept].mean(0))  # the kept demos' statistics
        assert load_demo_dataset(cache, chunk_size=8, num_demos=9).seeds == full.seeds  # at most what it holds
        for other in (dict(num_demos=5), dict(num_demos=2, control_mode="pd_ee_delta_pose"), dict(num_demos=2, frame_stride=4)):
            assert find_larger_cache(DemoDatasetSpec(**{**SMOKE_DEMOS, **other}), demo_root) is None, other
        with pytest.raises(ValueError, match="num_demos=0"):
            load_demo_dataset(cache, chunk_size=8, num_demos=0)

    @pytest.mark.slow  # 30-80 s: simulator replays or another build
    def test_another_rendering_reuses_the_recorded_trajectories(self, cache, tmp_path, capsys):
        """Another image size or frame stride of the same demos renders the recorded states: the expert
        (or planner) does not run again, and the rows are those demos at the new settings."""
        import shutil

        from crl.data.dataset import TRAJECTORIES, find_recorded_trajectories

        root = tmp_path / "data"
        recorded = root / cache.name
        shutil.copytree(cache, recorded)
        spec = DemoDatasetSpec(**{**SMOKE_DEMOS, "num_demos": 2, "image_size": 32, "frame_stride": 4})
        for other in (dict(num_demos=5), dict(control_mode="pd_ee_delta_pose"), dict(source="planner"), dict(task="PushCube")):
            assert find_recorded_trajectories(DemoDatasetSpec(**{**SMOKE_DEMOS, "image_size": 32, **other}), root) is None, other
        assert find_larger_cache(spec, root) is None  # not the same rendering: the larger-cache shortcut does not apply

        built = build_demo_dataset(spec, root)
        assert built == root / spec.key and "rendering the recorded trajectories" in capsys.readouterr().out
        meta = json.loads((built / META_FILE).read_text())
        assert meta["trajectories_from"] == str(recorded) and set(meta["timings"]) == {"copy_s", "render_s"}
        old = json.loads((cache / META_FILE).read_text())
        assert meta["seeds"] == old["seeds"][:2]
        ds, full = load_demo_dataset(built, chunk_size=8), load_demo_dataset(cache, chunk_size=8, num_demos=2)
        assert ds.data[(*keys.IMAGE_KEY, "base_camera")].shape[1:] == (3, 32, 32)
        assert ds.data["step"].remainder(4).eq(0).all() and ds.data.shape[0] > full.data.shape[0]  # stride 4, not 8
        every_8th = ds.data["step"].remainder(8).eq(0)
        assert torch.equal(ds.data[keys.ACTION_CHUNK_KEY][every_8th], full.data[keys.ACTION_CHUNK_KEY])  # the same demos
        assert torch.allclose(ds.data[keys.STATE_KEY][every_8th], full.data[keys.STATE_KEY])
        with h5py.File(built / TRAJECTORIES) as new, h5py.File(cache / TRAJECTORIES) as source:
            assert all(torch.equal(torch.as_tensor(new[k]["actions"][:]), torch.as_tensor(source[k]["actions"][:])) for k in new)

    @pytest.mark.slow  # 30-80 s: simulator replays or another build
    def test_a_robot_that_starts_elsewhere_never_renders_recorded_demos(self, cache, tmp_path):
        """``panda_wristcam`` moves as ``panda`` (one kinematic chain, a camera more), so its specs find ``panda``'s
        recorded trajectories; but ManiSkill's table scenes reset it with the hand turned 90 degrees, so PickCube's
        demos are not its demos: the start check refuses them (the build then makes its own: slow tier)."""
        import shutil

        from crl.data.dataset import StartMismatch, _check_start, _match_robot_names, find_recorded_trajectories
        from crl.envs import ManiSkillEnv

        root = tmp_path / "data"
        shutil.copytree(cache, root / cache.name)
        wrist = dict(robot_uids="panda_wristcam", cameras=("base_camera", "hand_camera"))
        assert find_recorded_trajectories(DemoDatasetSpec(**{**SMOKE_DEMOS, **wrist}), root) == root / cache.name
        assert find_recorded_trajectories(DemoDatasetSpec(**{**SMOKE_DEMOS, "robot_uids": "xarm6_robotiq"}), root) is None
        seed = json.loads((cache / META_FILE).read_text())["seeds"][0]
        with h5py.File(cache / "trajectories.h5") as f:
            states = {kind: {n: torch.from_numpy(v[:]) for n, v in f["traj_0"]["env_states"][kind].items()}
                      for kind in f["traj_0"]["env_states"]}
        for robot in ("panda", "panda_wristcam"):
            env = ManiSkillEnv("PickCube", image_size=64, **({**wrist, "robot_uids": robot} if robot != "panda" else {}))
            try:
                env.set_seed(seed)
                env.reset()
                renamed, recorded_by = _match_robot_names(states, env)
                assert set(renamed["articulations"]) == {robot}
                if robot == "panda":  # the robot that recorded them: nothing renamed, and its start is theirs
                    assert recorded_by is None
                    _check_start(renamed, env, seed, "panda")
                    continue
                assert recorded_by == "panda"
                # the wrist joint, turned by pi / 2 at reset
                with pytest.raises(StartMismatch, match=r"PickCube-v1 resets panda_wristcam elsewhere than the recorded demos "
                                                        r"start \(seed \d+, largest state difference 1\.5\d+; recorded by panda\)"):
                    _check_start(renamed, env, seed, recorded_by)
            finally:
                env.close()

    def test_cache_key_names_what_changes_the_data(self):
        base = DemoDatasetSpec(**SMOKE_DEMOS)
        for change in (dict(num_demos=5), dict(image_size=128), dict(frame_stride=4), dict(control_mode="pd_ee_delta_pose"),
                       dict(task="PushCube"), dict(cameras=("base_camera", "hand_camera"), robot_uids="panda_wristcam"),
                       dict(camera_views={"base_camera": {"fov": 1.2}}), dict(camera_views={}), dict(source="planner"),
                       dict(expert_noise=0.1)):
            assert DemoDatasetSpec(**{**SMOKE_DEMOS, **change}).key != base.key, change

    def test_an_added_cameras_view_is_named_whole_in_the_key(self):
        """A camera crl adds (PegInsertionSide's ``hole_camera``) keys its cache by its whole view: given or taken from
        the registry, the same view is the same key, and a field of it changed is another; no PegInsertionSide cache
        that renders only the task's cameras changed its name (the front-view and wrist-camera keys built before it)."""
        from crl.envs.tasks import PEG_HOLE_VIEW, PEG_INSERTION_VIEW

        peg = dict(task="PegInsertionSide", num_demos=400, image_size=128, frame_stride=4)
        assert DemoDatasetSpec(**peg).key == "PegInsertionSide-400demos-128px-s4-f6d6e2f807"
        assert DemoDatasetSpec(**peg, robot_uids="panda_wristcam", cameras=("base_camera", "hand_camera")).key.endswith("b1af7bfe50")
        two = dict(peg, cameras=("base_camera", "hole_camera"))
        spec = DemoDatasetSpec(**two)
        assert spec.camera_views == {**PEG_INSERTION_VIEW, **PEG_HOLE_VIEW}
        assert DemoDatasetSpec(**two, camera_views={**PEG_INSERTION_VIEW, **PEG_HOLE_VIEW}).key == spec.key
        wider = DemoDatasetSpec(**two, camera_views={**PEG_INSERTION_VIEW, "hole_camera": {"fov": 0.9}})
        assert wider.camera_views["hole_camera"] == {**PEG_HOLE_VIEW["hole_camera"], "fov": 0.9} and wider.key != spec.key

    def test_cache_keys_predate_sources(self):
        """Adding data.source (and data.expert_noise, data.expert_detour) kept the name of every motion-planner cache built
        before it (here: PickCube's, 400 demos at 64 px)."""
        spec = DemoDatasetSpec(task="PickCube", num_demos=400, image_size=64, frame_stride=4, source="planner")
        assert spec.source == "planner" and spec.key == "PickCube-400demos-64px-s4-" + spec.key.rsplit("-", 1)[1]
        fields = {k: v for k, v in __import__("dataclasses").asdict(spec).items() if k not in ("source", "expert_noise", "expert_detour")}
        import hashlib

        assert spec.key.endswith(hashlib.sha1(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:10])

    def test_incomplete_cache_is_not_used(self, cache, tmp_path):
        """A directory without meta.json (an interrupted build) is never loaded as a dataset."""
        broken = tmp_path / cache.name
        broken.mkdir()
        with pytest.raises(FileNotFoundError, match="no complete demo cache"):
            load_demo_dataset(broken, chunk_size=8)


class TestExpertDemos:
    """``source="expert"``: the scripted expert's episodes, recorded in the control mode (no conversion)."""

    def test_successful_demos_in_the_control_mode_without_conversion(self, cache):
        meta = json.loads((cache / META_FILE).read_text())
        assert meta["seeds"] == [0, 1, 2, 3] and meta["spec"]["source"] == "expert"
        assert set(meta["timings"]) == {"expert_s", "render_s"}  # nothing planned, nothing converted
        with h5py.File(cache / "trajectories.h5") as f:
            assert len(f) >= 4 and all(bool(f[k]["success"][-1]) and not f[k]["success"][:-1].any() for k in f)
            assert f["traj_0"]["actions"].shape[-1] == 4

    @pytest.mark.slow  # 30-80 s: simulator replays or another build
    def test_recorded_actions_replayed_in_the_crl_env_succeed(self, cache):
        from crl.envs import ManiSkillEnv

        ds = load_demo_dataset(cache, chunk_size=8)
        with h5py.File(cache / "trajectories.h5") as f:
            actions = torch.from_numpy(f["traj_1"]["actions"][:])
        env = ManiSkillEnv("PickCube", image_size=64)
        try:
            success = replay_success(env, ds.seeds[1], actions)
        finally:
            env.close()
        assert success[-1] and not any(success[:-1])
        assert ds.data[(*keys.IMAGE_KEY, "base_camera")].float().std() > 5 and ds.data[keys.STATE_KEY].shape[-1] == 29  # every entry

    def test_the_default_source_falls_back_to_the_planner_where_the_expert_cannot_act(self):
        assert DemoDatasetSpec(**SMOKE_DEMOS).source == "expert"
        assert DemoDatasetSpec(**{**SMOKE_DEMOS, "control_mode": "pd_ee_delta_pose"}).source == "planner"
        assert DemoDatasetSpec(task="PegInsertionSide", num_demos=1, image_size=64).source == "expert"
        assert DemoDatasetSpec(task="PegInsertionSide", num_demos=1, image_size=64, control_mode="pd_ee_delta_pos").source == "planner"


@contextmanager
def maniskill_env(env_id: str, **kwargs):
    """A raw ManiSkill env on the CPU simulator (crl's own tasks registered), closed afterwards."""
    import gymnasium as gym

    from crl.envs.registered import register_tasks
    from crl.envs.vulkan import configure_vulkan

    configure_vulkan()
    register_tasks()
    env = gym.make(env_id, sim_backend="physx_cpu", render_backend="cpu", **kwargs)
    try:
        yield env
    finally:
        env.close()


class TestExpertNoise:
    """``data.expert_noise`` (DART): the env executes the expert's action plus noise; the file records the action as given."""

    def test_noise_moves_the_arms_never_the_grippers_and_repeats_with_the_seed(self):
        from crl.data.demos import execution_noise

        with maniskill_env("PickCube-v1", obs_mode="state", control_mode="pd_ee_delta_pos") as env:
            noisy = execution_noise(env, 0.5)
            noisy.generator.manual_seed(3)
            first = noisy.action(torch.zeros(4))
            assert (first[:3] != 0).all() and first[3] == 0 and first.abs().max() <= 1
            noisy.generator.manual_seed(3)
            assert torch.equal(noisy.action(torch.zeros(4)), first)
            assert noisy.action(torch.full((4,), 0.99)).max() <= 1.0  # clipped to the action space
            two_arms = execution_noise(env, 0.5, num_agents=2).action(torch.zeros(8))
            assert two_arms[3] == 0 and two_arms[7] == 0 and (two_arms[[0, 1, 2, 4, 5, 6]] != 0).all()
            brief = execution_noise(env, 0.5, steps=2)  # the approach only: a noised arm is never still
            brief.reset(seed=0)
            assert [bool(brief.action(torch.zeros(4)).any()) for _ in range(3)] == [True, True, False]
            brief.reset(seed=0)
            assert brief.action(torch.zeros(4)).any()  # counted per episode

    def test_noise_is_refused_where_it_cannot_apply(self):
        with pytest.raises(ValueError, match=r"data.expert_noise=0.2: a standard deviation >= 0 for data.source=expert .*data.source=planner"):
            DemoDatasetSpec(**{**SMOKE_DEMOS, "source": "planner", "expert_noise": 0.2})
        with pytest.raises(ValueError, match=r"data.expert_noise=-0.1"):
            DemoDatasetSpec(**{**SMOKE_DEMOS, "expert_noise": -0.1})
        assert DemoDatasetSpec(**SMOKE_DEMOS).key == DemoDatasetSpec(**{**SMOKE_DEMOS, "expert_noise": 0.0}).key  # caches before it


class TestExpertDetour:
    """``data.expert_detour``: the first k steps reach toward a cube the task does not name; the file records the expert's action."""

    @pytest.mark.slow  # expert episodes in the simulator
    def test_the_arm_heads_for_another_cube_then_the_expert_recovers(self):
        from crl.data.demos import execution_detour
        from crl.experts import make_expert

        with maniskill_env("PickRedCube-v2", obs_mode="state_dict", control_mode="pd_ee_delta_pos") as env:
            detour, expert = execution_detour(env, 8), make_expert("PickRedCube-v2")
            drawn, solved = [], 0
            for seed in range(4):
                detour.generator.manual_seed(seed)
                detour.reset(seed=seed)
                base = env.unwrapped
                assert detour.decoy is not base.cube and detour.decoy in base.cubes.values()
                drawn.append((detour.steps, detour.decoy.name))
                start = (base.agent.tcp.pose.p[0, :2] - detour.decoy.pose.p[0, :2]).norm()
                for t in range(1, 80):
                    given, counted = expert(detour), detour.t
                    executed = detour.action(given)  # what step() will execute (it calls action() itself)
                    detour.t = counted
                    if t <= detour.steps:
                        assert not torch.equal(executed, given)  # the decoy's reach, not the expert's
                    else:
                        assert torch.equal(executed, given)
                    _, _, _, _, info = detour.step(given)
                    if t == detour.steps:  # arrived toward the decoy
                        assert (base.agent.tcp.pose.p[0, :2] - detour.decoy.pose.p[0, :2]).norm() < start
                    if bool(info["success"].reshape(-1)[0]):
                        solved += 1
                        break
            assert solved == 4  # the expert picks the named cube from wherever the detour left the arm
            assert len({s for s, _ in drawn}) > 1  # the detour's length varies per seed
            detour.generator.manual_seed(0)
            detour.reset(seed=0)
            assert (detour.steps, detour.decoy.name) == drawn[0]  # and repeats with it
        with maniskill_env("PickCube-v1", obs_mode="state") as plain:
            with pytest.raises(ValueError, match=r"data.expert_detour needs a scene with cubes the task does not name .*PickCube-v1"):
                execution_detour(plain, 4)

    def test_detours_are_refused_where_they_cannot_apply(self):
        with pytest.raises(ValueError, match=r"data.expert_detour=4: .*here PickCube with data.source=expert"):
            DemoDatasetSpec(**{**SMOKE_DEMOS, "expert_detour": 4})
        with pytest.raises(ValueError, match=r"data.expert_detour=4: .*here PickRedCube with data.source=planner"):
            DemoDatasetSpec(task="PickRedCube", num_demos=1, image_size=64, source="planner", expert_detour=4)
        with pytest.raises(ValueError, match=r"data.expert_detour=-1"):
            DemoDatasetSpec(task="PickRedCube", num_demos=1, image_size=64, source="expert", expert_detour=-1)
        spec = DemoDatasetSpec(task="PickRedCube", num_demos=1, image_size=64, source="expert")
        assert spec.key == DemoDatasetSpec(task="PickRedCube", num_demos=1, image_size=64, source="expert", expert_detour=0).key
        assert spec.key != DemoDatasetSpec(task="PickRedCube", num_demos=1, image_size=64, source="expert", expert_detour=4).key


@pytest.mark.slow  # ~80 s to plan and convert 4 demos, then ~2 min of conversions; TestBuildDemoDataset covers the cache on expert demos
class TestPlannerDemos:
    """``source="planner"``: ManiSkill's motion-planning solutions, converted to the control mode."""

    def test_planned_demos_are_converted_and_succeed(self, planner_cache):
        meta = json.loads((planner_cache / META_FILE).read_text())
        assert len(meta["seeds"]) == len(set(meta["seeds"])) == 4 and meta["spec"]["source"] == "planner"
        assert {"plan_s", "convert_s", "render_s"} <= set(meta["timings"])
        with h5py.File(planner_cache / "trajectories.h5") as f:
            assert all(bool(f[k]["success"][-1]) for k in f)
            assert f["traj_0"]["actions"].shape[-1] == 4  # converted from pd_joint_pos to pd_ee_delta_pos
        ds = load_demo_dataset(planner_cache, chunk_size=8)
        assert ds.data[(*keys.IMAGE_KEY, "base_camera")].float().std() > 5 and ds.data[keys.STATE_KEY].shape[-1] == 29

    def test_a_planner_cache_never_serves_an_expert_request(self, planner_cache, smoke_cache, demo_root):
        assert find_larger_cache(DemoDatasetSpec(**{**SMOKE_DEMOS, "num_demos": 2, "source": "expert"}), demo_root) == smoke_cache
        assert find_larger_cache(DemoDatasetSpec(**{**PLANNER_DEMOS, "num_demos": 2}), demo_root) == planner_cache

    def test_interrupted_build_leaves_no_cache(self, planner_cache, tmp_path, monkeypatch):
        """Interrupt a build half-way: nothing that looks complete is left, and the next build starts clean."""
        import crl.data.dataset as dataset

        spec = DemoDatasetSpec(task="PickCube", num_demos=2, image_size=64, frame_stride=16,
                               demo_path=str(planner_cache / "trajectories.h5"))

        def interrupted(*args, **kwargs):
            raise KeyboardInterrupt

        monkeypatch.setattr(dataset, "_render", interrupted)
        with pytest.raises(KeyboardInterrupt):
            build_demo_dataset(spec, tmp_path)
        assert not (tmp_path / spec.key).exists()
        partial = list(tmp_path.glob(f".partial-{spec.key}-*"))
        assert len(partial) == 1
        monkeypatch.undo()
        cache = build_demo_dataset(spec, tmp_path)
        assert (cache / META_FILE).is_file() and not list(tmp_path.glob(".partial-*"))
        assert len(json.loads((cache / META_FILE).read_text())["seeds"]) == 2


class TestBadInput:
    def test_bad_source(self):
        with pytest.raises(ValueError, match=r"data.source='teleop' is not a demo source; expected one of \['planner', 'expert', 'lerobot', 'rlds'\]"):
            DemoDatasetSpec(task="PickCube", num_demos=1, image_size=64, source="teleop")
        with pytest.raises(ValueError, match="data.source=expert: the PegInsertionSide-v1 expert acts in pd_ee_delta_pose, not control_mode=pd_ee_delta_pos"):
            DemoDatasetSpec(task="PegInsertionSide", num_demos=1, image_size=64, source="expert", control_mode="pd_ee_delta_pos")
        with pytest.raises(ValueError, match="the PickCube-v1 expert acts in pd_ee_delta_pos, not control_mode=pd_joint_delta_pos"):
            DemoDatasetSpec(task="PickCube", num_demos=1, image_size=64, source="expert", control_mode="pd_joint_delta_pos")

    def test_every_read_source_has_a_format(self):
        from crl.data.dataset import READ_SOURCES
        from crl.data.sources import DATASET_SOURCES

        assert READ_SOURCES == tuple(DATASET_SOURCES)

    def test_unknown_task(self):
        with pytest.raises(ValueError, match="unknown task 'PickSphere'"):
            DemoDatasetSpec(task="PickSphere", num_demos=1, image_size=64)

    def test_missing_demo_path(self, tmp_path):
        with pytest.raises(FileNotFoundError, match=r"data.demo_path=.*nope.h5 does not exist"):
            DemoDatasetSpec(task="PickCube", num_demos=1, image_size=64, demo_path=str(tmp_path / "nope.h5"))

    def test_damaged_demo_files_are_named_before_any_work(self, cache, tmp_path):
        import shutil

        h5 = tmp_path / "demos.h5"
        shutil.copy(cache / "trajectories.h5", h5)
        with pytest.raises(FileNotFoundError, match=r"demos.h5 has no demos.json beside it"):
            DemoDatasetSpec(task="PickCube", num_demos=1, image_size=64, demo_path=str(h5))
        shutil.copy(cache / "trajectories.json", tmp_path / "demos.json")
        h5.write_bytes(h5.read_bytes()[:4096])  # truncated
        with pytest.raises(ValueError, match=r"demos.h5 is not a readable HDF5 file \(truncated or corrupt\?\)"):
            DemoDatasetSpec(task="PickCube", num_demos=1, image_size=64, demo_path=str(h5))
        assert sorted(p.name for p in tmp_path.iterdir()) == ["demos.h5", "demos.json"]  # nothing written

    @pytest.mark.slow  # 30-80 s: simulator replays or another build
    def test_a_failed_build_leaves_nothing(self, cache, tmp_path, monkeypatch):
        import crl.data.dataset as dataset

        def failing(*args, **kwargs):
            raise RuntimeError("renderer failed")

        monkeypatch.setattr(dataset, "_render", failing)
        spec = DemoDatasetSpec(task="PickCube", num_demos=2, image_size=64, frame_stride=16,
                               demo_path=str(cache / "trajectories.h5"))
        with pytest.raises(RuntimeError, match="renderer failed"):
            build_demo_dataset(spec, tmp_path)
        assert list(tmp_path.iterdir()) == []

    @pytest.mark.slow  # 30-80 s: simulator replays or another build
    def test_another_robots_recording_that_starts_elsewhere_is_refused_and_leaves_nothing(self, cache, tmp_path):
        """A user's file recorded by ``panda`` asked for ``panda_wristcam`` on a table scene: the start check that guards
        cache reuse guards it too (the demos would start with the hand turned 90 degrees from where evaluation does)."""
        from crl.data.dataset import StartMismatch

        spec = DemoDatasetSpec(task="PickCube", num_demos=1, image_size=32, frame_stride=16, robot_uids="panda_wristcam",
                               cameras=("base_camera", "hand_camera"), demo_path=str(cache / "trajectories.h5"))
        with pytest.raises(StartMismatch, match=r"PickCube-v1 resets panda_wristcam elsewhere than the recorded demos start "
                                                r"\(seed \d+, .*; recorded by panda\): .* \(record data.demo_path=.*trajectories.h5 "
                                                r"with panda_wristcam, or leave env.robot_uids at the recording's\)"):
            build_demo_dataset(spec, tmp_path)
        assert list(tmp_path.iterdir()) == []

    def test_bad_counts(self):
        with pytest.raises(ValueError, match="num_demos=0"):
            DemoDatasetSpec(task="PickCube", num_demos=0, image_size=64)
        with pytest.raises(ValueError, match="frame_stride=0"):
            DemoDatasetSpec(task="PickCube", num_demos=1, image_size=64, frame_stride=0)

    def test_task_without_a_planner(self, tmp_path):
        from crl.data.demos import plan_demos
        from crl.envs import get_task

        with pytest.raises(ValueError, match="no motion-planning solution for TwoRobotStackCube-v1"):
            plan_demos(get_task("TwoRobotStackCube"), 1, tmp_path)


@pytest.mark.slow  # ~100 s (two-arm expert demos and their frames); the slow two-arm smoke run also covers the path
class TestTwoArmDemos:
    """Two-robot tasks: the two-arm expert's episodes, recorded flat (ManiSkill's FlattenActionSpaceWrapper) in the env's layout."""

    @pytest.fixture(scope="class")
    def two_arm_cache(self, demo_root):
        spec = DemoDatasetSpec(task="TwoRobotPickCube", num_demos=2, image_size=64, frame_stride=8)
        assert spec.source == "expert"  # no planner for two robots
        return build_demo_dataset(spec, demo_root)

    def test_flat_actions_replayed_in_the_crl_env_succeed(self, two_arm_cache):
        from crl.envs import ManiSkillEnv

        ds = load_demo_dataset(two_arm_cache, chunk_size=8)
        episodes = TensorDict.load_memmap(two_arm_cache / "episodes")
        length = int(episodes["length"][1])
        actions = episodes[keys.ACTION_KEY][1, :length]
        assert actions.shape[-1] == 8 and ds.data[keys.ACTION_CHUNK_KEY].shape[-2:] == (8, 8)
        env = ManiSkillEnv("TwoRobotPickCube", image_size=64)
        try:
            # both arms act in the recorded demo: each slice of the layout moves
            assert all(actions[:, sl].abs().sum() > 0 for sl in env.action_layout.values())
            success = replay_success(env, ds.seeds[1], actions)
        finally:
            env.close()
        assert success[-1] and not any(success[:-1])
        assert ds.instruction == "with both arms, bring the red cube to the goal"


def _part(task: str, episodes: int, rows_per_episode: int, seed: int) -> DemoDataset:
    """A dataset of random rows (as load_demo_dataset lays them out) with its own statistics."""
    from tensordict import TensorDict

    from crl import keys
    from crl.data.dataset import statistics

    g = torch.Generator().manual_seed(seed)
    n = episodes * rows_per_episode
    data = TensorDict({
        keys.STATE_KEY: torch.randn(n, 5, generator=g) * (seed + 1), keys.ACTION_CHUNK_KEY: torch.randn(n, 8, 4, generator=g),
        keys.ACTION_IS_PAD_KEY: torch.zeros(n, 8, dtype=torch.bool),
        "episode": torch.arange(episodes).repeat_interleave(rows_per_episode), "step": torch.arange(n) % rows_per_episode,
    }, batch_size=[n])
    actions = torch.randn(3 * n, 4, generator=g) + seed  # every demo step's action (more than the rendered rows)
    stats = {**statistics("state", data[keys.STATE_KEY]), **statistics("action", actions)}
    part = DemoDataset(data=data, instruction=f"{task} it", stats=stats, seeds=list(range(episodes)),
                       meta={"task": task, "num_steps": 3 * n, "proprio": ["qpos"]})
    part.actions = actions  # for the test's own reference statistics
    return part


class TestCombineDatasets:
    def test_rows_carry_their_phrasing_and_statistics_are_exact(self):
        from crl import keys
        from crl.data.dataset import combine_datasets, statistics

        a, b = _part("pick", 4, 3, seed=0), _part("stack", 2, 5, seed=1)
        combined = combine_datasets([(a, ["pick it", "lift it"]), (b, ["stack it"])])
        assert combined.instructions == ["pick it", "lift it", "stack it"]
        assert combined.data.shape[0] == 12 + 10
        texts = combined.instruction_texts(combined.data[keys.INSTRUCTION_ID_KEY])
        assert texts[:12] == ["pick it"] * 3 + ["lift it"] * 3 + ["pick it"] * 3 + ["lift it"] * 3  # episodes in turn
        assert texts[12:] == ["stack it"] * 10
        assert combined.data["episode"].unique().tolist() == list(range(6))  # unique across the parts
        state = statistics("state", torch.cat([a.data[keys.STATE_KEY], b.data[keys.STATE_KEY]]))
        action = statistics("action", torch.cat([a.actions, b.actions]))
        for name, value in {**state, **action}.items():
            torch.testing.assert_close(combined.stats[name], value, rtol=1e-5, atol=1e-5)
        assert combined.meta["tasks"] == ["pick", "stack"] and combined.meta["num_steps"] == 36 + 30
        # the meta describes the whole set: shared entries, no first-task-only "task", each part's own meta kept
        assert "task" not in combined.meta and combined.meta["proprio"] == ["qpos"]
        assert [m["task"] for m in combined.meta["parts"]] == ["pick", "stack"]

    def test_layouts_must_match(self):
        from crl import keys
        from crl.data.dataset import combine_datasets

        a, b = _part("pick", 2, 2, seed=0), _part("stack", 2, 2, seed=1)
        b.data[keys.STATE_KEY] = torch.zeros(4, 7)
        with pytest.raises(ValueError, match=r"observation.*is \(7,\) per row in stack but \(5,\) in pick"):
            combine_datasets([(a, ["a"]), (b, ["b"])])
        with pytest.raises(ValueError, match="must be a non-empty list"):
            combine_datasets([(a, "pick it")])


@pytest.mark.slow  # ~100 s (its expert's demos: 4 s each, plus two process pools); the fix it guards is in _render_episode
class TestPegInsertionSideDemos:
    """PegInsertionSide builds a peg and a box of new sizes at every reset (not in any state dict): its
    frames must be rendered in the scene of the demo's own seed, not in the renderer's."""

    @pytest.fixture(scope="class")
    def peg_cache(self, demo_root):
        spec = DemoDatasetSpec(task="PegInsertionSide", num_demos=2, image_size=32, frame_stride=16)
        assert spec.source == "expert" and spec.control_mode == "pd_ee_delta_pose"
        return build_demo_dataset(spec, demo_root)

    def test_frames_show_the_demos_own_scene_and_its_actions_succeed(self, peg_cache):
        from crl.envs import ManiSkillEnv

        ds = load_demo_dataset(peg_cache, chunk_size=8)
        episodes = TensorDict.load_memmap(peg_cache / "episodes")
        assert ds.seeds == [0, 1]
        env = ManiSkillEnv("PegInsertionSide", image_size=32)
        try:
            # the renderer's own scene is seed 0's (its first reset): seed 1's peg and box differ from it
            for episode in (1, 0):
                first = ds.data[(ds.data["episode"] == episode).nonzero()[0, 0]]
                env.set_seed(ds.seeds[episode])
                live = env.reset()
                assert torch.equal(live[(*keys.IMAGE_KEY, "base_camera")], first[(*keys.IMAGE_KEY, "base_camera")])
        finally:
            env.close()
        env = ManiSkillEnv("PegInsertionSide", obs_mode="state")  # the replay needs no frames
        try:
            length = int(episodes["length"][1])
            success = replay_success(env, ds.seeds[1], episodes[keys.ACTION_KEY][1, :length])
        finally:
            env.close()
        assert success[-1] and not any(success[:-1])
        assert ds.data[keys.STATE_KEY].shape[-1] == 9 + 9 + 7  # every cached entry: qpos, qvel, tcp_pose

    def test_a_wrist_camera_renders_the_recorded_demos(self, peg_cache, demo_root, capsys):
        """PegInsertionSide resets every robot to one pose (ManiSkill's task sets the qpos), so ``panda``'s recorded
        demos are ``panda_wristcam``'s: the wrist camera renders them (no expert run), as the live env shows it."""
        from crl.envs import ManiSkillEnv

        wrist = dict(robot_uids="panda_wristcam", cameras=("base_camera", "hand_camera"))
        spec = DemoDatasetSpec(task="PegInsertionSide", num_demos=2, image_size=32, frame_stride=16, **wrist)
        built = build_demo_dataset(spec, demo_root)
        assert json.loads((built / META_FILE).read_text())["trajectories_from"] == str(peg_cache)
        ds, base = load_demo_dataset(built, chunk_size=8), load_demo_dataset(peg_cache, chunk_size=8)
        hand = ds.data[(*keys.IMAGE_KEY, "hand_camera")]
        assert hand.shape == (base.data.shape[0], 3, 32, 32) and hand.float().std() > 5
        assert torch.equal(ds.data[keys.ACTION_CHUNK_KEY], base.data[keys.ACTION_CHUNK_KEY])  # the same demos
        env = ManiSkillEnv("PegInsertionSide", image_size=32, **wrist)
        try:
            for episode in (1, 0):
                first = ds.data[(ds.data["episode"] == episode).nonzero()[0, 0]]
                env.set_seed(ds.seeds[episode])
                live = env.reset()
                for camera in wrist["cameras"]:  # the recorded state is the reset's to float precision: a pixel's
                    # channel may round the other way (seed 0's wrist view: 3 of 3,072 values off by 1)
                    gap = (live[(*keys.IMAGE_KEY, camera)].int() - first[(*keys.IMAGE_KEY, camera)].int()).abs()
                    assert gap.max() <= 1 and gap.bool().float().mean() < 0.01, (episode, camera)
        finally:
            env.close()

    def test_a_camera_crl_adds_renders_the_recorded_demos(self, peg_cache, demo_root):
        """The static ``hole_camera`` crl adds to the scene changes no state: the recorded demos render with it (no
        expert run), each first frame the live env's reset frame, the base camera's frames and the actions unchanged."""
        from crl.envs import ManiSkillEnv

        cameras = ("base_camera", "hole_camera")
        built = build_demo_dataset(DemoDatasetSpec(task="PegInsertionSide", num_demos=2, image_size=32, frame_stride=16,
                                                   cameras=cameras), demo_root)
        assert json.loads((built / META_FILE).read_text())["trajectories_from"] == str(peg_cache)
        ds, base = load_demo_dataset(built, chunk_size=8), load_demo_dataset(peg_cache, chunk_size=8)
        assert torch.equal(ds.data[(*keys.IMAGE_KEY, "base_camera")], base.data[(*keys.IMAGE_KEY, "base_camera")])
        assert torch.equal(ds.data[keys.ACTION_CHUNK_KEY], base.data[keys.ACTION_CHUNK_KEY])
        env = ManiSkillEnv("PegInsertionSide", image_size=32, cameras=cameras)
        try:
            for episode in (1, 0):
                first = ds.data[(ds.data["episode"] == episode).nonzero()[0, 0]]
                env.set_seed(ds.seeds[episode])
                live = env.reset()
                assert torch.equal(live[(*keys.IMAGE_KEY, "hole_camera")], first[(*keys.IMAGE_KEY, "hole_camera")]), episode
        finally:
            env.close()

    def test_the_planners_wrist_camera_demos_render_for_panda(self, tmp_path):
        """ManiSkill's planner plans PegInsertionSide with its registered ``panda_wristcam``; crl renders it for ``panda``
        (the recording renamed, so its start is checked): the task sets both robots' start, so the check passes."""
        spec = DemoDatasetSpec(task="PegInsertionSide", num_demos=1, image_size=32, frame_stride=16, source="planner")
        built = build_demo_dataset(spec, tmp_path)
        with h5py.File(built / "trajectories.h5") as f:  # as recorded; renamed only where rendered
            assert len(f) >= 1 and all(set(f[k]["env_states"]["articulations"]) == {"panda_wristcam"} for k in f)
        meta = json.loads((built / META_FILE).read_text())
        assert spec.robot_uids == "panda" and len(meta["seeds"]) == 1 and "plan_s" in meta["timings"]

    def test_a_robot_that_starts_elsewhere_makes_its_own_demos(self, smoke_cache, tmp_path, capsys):
        """PickCube with ``panda_wristcam`` (its hand starts turned): the recorded ``panda`` demos are refused at the
        start check and the expert runs for this robot instead; the cache's first wrist frame is the live env's."""
        import shutil

        from crl.envs import ManiSkillEnv

        root = tmp_path / "data"
        shutil.copytree(smoke_cache, root / smoke_cache.name)
        wrist = dict(robot_uids="panda_wristcam", cameras=("base_camera", "hand_camera"))
        built = build_demo_dataset(DemoDatasetSpec(**{**SMOKE_DEMOS, "num_demos": 1, **wrist}), root)
        out = capsys.readouterr().out
        assert "resets panda_wristcam elsewhere than the recorded demos start" in out and "looking for demos of panda_wristcam itself" in out
        meta = json.loads((built / META_FILE).read_text())
        assert "trajectories_from" not in meta and "expert_s" in meta["timings"]
        assert meta["refused_trajectories"] == str(root / smoke_cache.name)
        ds = load_demo_dataset(built, chunk_size=8)
        env = ManiSkillEnv("PickCube", image_size=64, **wrist)
        try:
            env.set_seed(ds.seeds[0])
            live = env.reset()  # to a channel's rounding (see the PegInsertionSide test above)
            gap = (live[(*keys.IMAGE_KEY, "hand_camera")].int() - ds.data[(*keys.IMAGE_KEY, "hand_camera")][0].int()).abs()
            assert gap.max() <= 1 and gap.bool().float().mean() < 0.01
        finally:
            env.close()
