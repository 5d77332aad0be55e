"""ManiSkill3 tasks on the CPU simulator as TorchRL environments, in TorchRL's VLA key layout.

One ``ManiSkillEnv`` hosts one simulator: the CPU simulator allows one env per process, so
``make_env(..., num_envs=N)`` runs N of them in spawned worker processes (TorchRL ``ParallelEnv``).

Output layout (batch size ``[]`` for one env, ``[N]`` for ``make_env(num_envs=N)``)::

    observation:
        image: {<camera>: uint8 [3, H, W]}    # one entry per configured camera ("rgb" mode only)
        state: float32 [state_dim]            # the task's proprio entries (TaskSpec.proprio), in ManiSkill's order
    language_instruction: str
    success: bool [1]                         # the task's success condition holds now
    episode_seed: int64 [1]                   # seed of this episode's initial scene
    reward, done, terminated, truncated       # after a step
"""

from __future__ import annotations

import importlib.util
from functools import partial
from typing import Any, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase, ParallelEnv
from torchrl.envs.common import _EnvWrapper

from crl import keys
from crl.envs.subgoals import SUBGOALS
from crl.envs.tasks import VIEW_FIELDS, TaskSpec, get_task
from crl.envs.vulkan import configure_vulkan

__all__ = ["ManiSkillWrapper", "ManiSkillEnv", "make_env", "env_from_config", "select_state_entries", "with_static_cameras",
           "OBS_MODES"]

_has_maniskill = importlib.util.find_spec("mani_skill") is not None
OBS_MODES = ("rgb", "state")


class ManiSkillWrapper(_EnvWrapper):
    """Wraps a ManiSkill3 gym env built with ``sim_backend="physx_cpu"`` and ``num_envs=1``.

    Args:
        env: the ManiSkill env (``gym.make(...)``), ``obs_mode`` ``"rgb"`` or ``"state"``.

    Keyword Args:
        instruction: the language instruction written at ``language_instruction``; a sequence of
            them: the episodes take them in turn from the first reset (as a suite's demos take
            their task's phrasings), each constant within its episode; seeding (``set_seed``, or
            ``reset(seed=...)``) starts the turn again, so a caller that seeds every reset always
            gets the first.
        cameras: cameras exposed under ``("observation", "image")``, in order. ``None``: all the
            env renders. A camera the env does not render is an error naming the ones it does.
        proprio: names of the ``agent`` / ``extra`` observation entries concatenated into
            ``("observation", "state")`` (e.g. ``["qpos", "tcp_pose"]``), kept in ManiSkill's order
            (:attr:`state_layout`); ``None``: all of them. An unknown name is an error naming the
            observed ones.
        ignore_terminations: never terminate on success (ManiSkill's evaluation protocol for
            policies learnt from demos: run the full episode, report success at any step).
        device: device of the output tensordicts.

    The action is one flat float vector. For multi-agent tasks ManiSkill's per-agent action dict
    is the concatenation of the agents' actions in the env's agent order, e.g. for
    ``TwoRobotPickCube`` with ``pd_ee_delta_pos``:
    ``[panda-0: dx dy dz gripper | panda-1: dx dy dz gripper]`` (see :attr:`action_layout`).

    Example:
        >>> import gymnasium as gym, mani_skill.envs
        >>> base = gym.make("PickCube-v1", obs_mode="rgb", sim_backend="physx_cpu", render_backend="cpu")
        >>> env = ManiSkillWrapper(base, instruction="pick up the red cube")
        >>> env.rollout(3)["observation", "image", "base_camera"].shape
        torch.Size([3, 3, 128, 128])
    """

    git_url = "https://github.com/haosulab/ManiSkill"
    libname = "mani_skill"

    def __init__(
        self,
        env=None,
        *,
        instruction: str | Sequence[str] = "",
        cameras: Sequence[str] | None = None,
        proprio: Sequence[str] | None = None,
        ignore_terminations: bool = False,
        **kwargs,
    ):
        self.instructions = (instruction,) if isinstance(instruction, str) else tuple(instruction)
        if not self.instructions or not all(isinstance(text, str) for text in self.instructions):
            raise ValueError(f"instruction={instruction!r}: expected a string or a non-empty sequence of strings")
        self.instruction = self.instructions[0]  # the current episode's
        self._episodes = 0  # resets so far: episode e has instructions[e % len(instructions)]
        self.cameras = tuple(cameras) if cameras is not None else None
        self.proprio = tuple(proprio) if proprio is not None else None
        self.ignore_terminations = ignore_terminations
        self._next_seed: int | None = None
        #: ManiSkill's boolean step ``info`` entries (e.g. ``is_grasped``, ``success``), each True once
        #: it has been True after some step of the current episode: which subgoals an episode reached
        self.episode_flags: dict[str, bool] = {}
        if env is not None:
            kwargs["env"] = env
        super().__init__(**kwargs)

    @property
    def lib(self):
        import mani_skill

        return mani_skill

    def _check_kwargs(self, kwargs: dict) -> None:
        if "env" not in kwargs:
            raise TypeError("ManiSkillWrapper needs the ManiSkill env to wrap: ManiSkillWrapper(env)")

    def _build_env(self, env, **kwargs):
        return env

    def _init_env(self) -> None:
        pass  # _make_specs already reset the env once

    # -- specs ----------------------------------------------------------------------------------

    def _make_specs(self, env) -> None:
        base = env.unwrapped
        # crl's extra subgoal flags for this task (crl.envs.subgoals), looked up once, not every step
        self._subgoals = SUBGOALS.get(getattr(base.spec, "id", None))
        if base.num_envs != 1:
            raise ValueError(
                f"ManiSkillWrapper hosts one simulator, got num_envs={base.num_envs}; "
                "use crl.envs.make_env(..., num_envs=N) for N processes"
            )
        self.obs_mode = base.obs_mode
        if self.obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode={self.obs_mode!r} is not supported; expected one of {OBS_MODES}")
        self._init_action_layout(env)
        obs, _ = env.reset(seed=0)
        rendered = tuple(obs["sensor_data"]) if self.obs_mode == "rgb" else ()
        if self.cameras is None:
            self.cameras = rendered
        unknown = [c for c in self.cameras if c not in rendered]
        if unknown:
            raise ValueError(
                f"unknown camera(s) {unknown} for {base.spec.id if base.spec else type(base).__name__} "
                f"(obs_mode={self.obs_mode!r}, robot_uids={base.robot_uids!r}); it renders {list(rendered)} "
                "(a wrist camera needs its robot, e.g. robot_uids='panda_wristcam'; a static camera is added where "
                "camera_views gives its fov, eye and target)"
            )
        #: every ``(group, ..., name)`` entry ManiSkill observes; ``state_layout``: those in the state
        self.full_state_layout = _leaf_paths(obs) if self.obs_mode == "rgb" else []
        self.state_layout = select_state_entries(self.full_state_layout, self.proprio)
        sample = TensorDict(self._read_obs(obs), batch_size=[])

        observation = Composite(state=Unbounded(sample["observation", "state"].shape, dtype=torch.float32), shape=())
        if self.cameras:
            observation["image"] = Composite(
                {c: Unbounded(sample["observation", "image", c].shape, dtype=torch.uint8) for c in self.cameras},
                shape=(),
            )
        self.observation_spec = Composite(
            {
                keys.OBSERVATION_KEY: observation,
                keys.INSTRUCTION_KEY: NonTensor(shape=(), example_data=self.instruction),
                keys.SUCCESS_KEY: Categorical(2, shape=(1,), dtype=torch.bool),
                keys.EPISODE_SEED_KEY: Unbounded(shape=(1,), dtype=torch.int64),
            },
            shape=(),
            device=self.device,
        )
        low, high = self._action_bounds
        self.action_spec = Bounded(low=low, high=high, shape=low.shape, dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            {k: Categorical(2, shape=(1,), dtype=torch.bool) for k in (keys.DONE_KEY, keys.TERMINATED_KEY, keys.TRUNCATED_KEY)},
            shape=(),
            device=self.device,
        )

    def _init_action_layout(self, env) -> None:
        import gymnasium as gym

        space = env.unwrapped.single_action_space
        parts = dict(space.spaces) if isinstance(space, gym.spaces.Dict) else {"": space}
        self.action_layout: dict[str, slice] = {}
        lows, highs, start = [], [], 0
        for name, sub in parts.items():
            if not isinstance(sub, gym.spaces.Box) or len(sub.shape) != 1:
                raise TypeError(f"action space {name!r} is {sub}; only flat Box actions are supported")
            self.action_layout[name] = slice(start, start + sub.shape[0])
            start += sub.shape[0]
            lows.append(torch.as_tensor(sub.low, dtype=torch.float32))
            highs.append(torch.as_tensor(sub.high, dtype=torch.float32))
        self._multi_agent = isinstance(space, gym.spaces.Dict)
        self._action_bounds = (torch.cat(lows), torch.cat(highs))

    # -- reading ManiSkill outputs --------------------------------------------------------------

    def _read_state(self, obs) -> torch.Tensor:
        if self.obs_mode == "state":
            return obs.reshape(-1).to(torch.float32)  # ManiSkill's own flat state vector
        parts = [torch.as_tensor(_leaf(obs, path)).reshape(-1).to(torch.float32) for path in self.state_layout]
        return torch.cat(parts) if parts else torch.zeros(0)

    def _read_obs(self, obs) -> dict:
        """The observation entries as a nested dict: one TensorDict is built per step, by the caller."""
        observation = {"state": self._read_state(obs)}
        if self.cameras:
            sensors = obs["sensor_data"]
            # (1, H, W, 3) -> (3, H, W)
            observation["image"] = {c: sensors[c]["rgb"][0].permute(2, 0, 1).contiguous() for c in self.cameras}
        return {
            keys.OBSERVATION_KEY: observation,
            keys.INSTRUCTION_KEY: self.instruction,
            keys.EPISODE_SEED_KEY: torch.tensor([int(self._env.unwrapped._episode_seed[0])], dtype=torch.int64),
        }

    # -- EnvBase API ----------------------------------------------------------------------------

    def _set_seed(self, seed: int | None) -> None:
        # ManiSkill seeds at reset: the next reset draws its scene from `seed`, later resets from
        # the sequence that seed starts, so the same seed replays the same episodes.
        self._next_seed = None if seed is None else int(seed)
        self._episodes = 0  # and the instructions start their turn again: the same seed, the same episodes, as told

    def _check_open(self) -> None:
        if self.is_closed:
            raise RuntimeError(f"this {type(self).__name__} ({self.task.env_id if hasattr(self, 'task') else 'ManiSkill'}) "
                               "is closed (a collector's shutdown() or close() closes its env): make a new one")

    def _reset(self, tensordict: TensorDictBase | None = None, seed: int | None = None, **kwargs) -> TensorDictBase:
        """``reset(seed=s)`` (gymnasium's spelling) is ``set_seed(s)`` then ``reset()``: TorchRL passes
        the keyword here, and an env that dropped it would run the episode unseeded, silently."""
        self._check_open()
        if seed is not None:
            self._set_seed(seed)
        obs, info = self._env.reset(seed=self._next_seed)
        self._next_seed = None
        self.episode_flags = {}
        self.instruction = self.instructions[self._episodes % len(self.instructions)]
        self._episodes += 1
        out = self._read_obs(obs)
        out[keys.SUCCESS_KEY] = _as_flag(info.get("success", False))
        out = TensorDict(out, batch_size=[], device=self.device)
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._check_open()
        action = self._check_action(tensordict.get(keys.ACTION_KEY))
        obs, reward, terminated, truncated, info = self._env.step(self._to_maniskill_action(action))
        success = _as_flag(info.get("success", False))
        self._note_flags(info)
        if self._subgoals is not None:
            self._note_flags(self._subgoals(self._env.unwrapped))
        terminated = torch.zeros(1, dtype=torch.bool) if self.ignore_terminations else _as_flag(terminated)
        truncated = _as_flag(truncated)
        out = self._read_obs(obs)
        out[keys.SUCCESS_KEY] = success
        out[keys.REWARD_KEY] = torch.as_tensor(reward, dtype=torch.float32).reshape(1)
        out[keys.TERMINATED_KEY] = terminated
        out[keys.TRUNCATED_KEY] = truncated
        out[keys.DONE_KEY] = terminated | truncated
        return TensorDict(out, batch_size=[], device=self.device)

    def render_human_view(self) -> torch.Tensor:
        """The scene from the task's human-view camera (ManiSkill's ``render_camera``, goal markers
        shown) as one ``(H, W, 3)`` uint8 frame: what a person watches, beside the policy's own
        cameras. Rendered only when called, so an evaluation pays for it only in the episodes it
        records. Its size is ``ManiSkillEnv(render_size=)`` (ManiSkill's task default otherwise).

        ManiSkill shows the hidden objects for this camera only: its sensor cameras hide them again
        before every capture, so a recorded episode's policy frames equal an unrecorded one's.
        """
        self._check_open()
        base = self._env.unwrapped
        image = base.render_rgb_array()
        if image is None:
            raise RuntimeError(f"{base.spec.id if base.spec else type(base).__name__} has no human-view camera to render")
        return torch.as_tensor(image)[0].to("cpu", torch.uint8)

    def _note_flags(self, info: dict) -> None:
        for name, value in info.items():
            if not isinstance(value, torch.Tensor) or value.dtype != torch.bool or value.numel() != 1:
                continue
            self.episode_flags[name] = self.episode_flags.get(name, False) or bool(value)

    def _check_action(self, action: torch.Tensor | None) -> torch.Tensor:
        expected = tuple(self.action_spec.shape)
        if action is None:
            raise KeyError(f"the input tensordict has no {keys.ACTION_KEY!r} entry")
        if tuple(action.shape) != expected:
            raise ValueError(f"action has shape {tuple(action.shape)}; expected {expected} ({self.action_layout_doc()})")
        if not torch.isfinite(action).all():
            bad = (~torch.isfinite(action)).nonzero().flatten().tolist()
            raise ValueError(f"action has non-finite values at indices {bad}: {action.tolist()}")
        return action

    def _to_maniskill_action(self, action: torch.Tensor):
        action = action.detach().to("cpu", torch.float32)
        if not self._multi_agent:
            return action
        return {name: action[sl] for name, sl in self.action_layout.items()}

    def observe_state(self, env_state: dict) -> TensorDict:
        """Set the simulator to a recorded ``env_state`` (ManiSkill ``get_state_dict`` layout) and
        return what the env would observe there: how demo frames are rendered without replaying.

        Contact-derived proprio entries (e.g. ``is_grasped``) need a physics step to update, so
        take the state vector from the recorded trajectory, not from here.
        """
        base = self._env.unwrapped
        base.set_state_dict(env_state)
        return TensorDict(self._read_obs(base.get_obs()), batch_size=[])

    def action_layout_doc(self) -> str:
        """Human-readable action layout, e.g. ``'panda-0: [0:4], panda-1: [4:8]'``."""
        return ", ".join(f"{name or 'action'}: [{sl.start}:{sl.stop}]" for name, sl in self.action_layout.items())

    def close(self, *, raise_if_closed: bool = True) -> None:
        if getattr(self, "_env", None) is not None:
            self._env.close()
        super().close(raise_if_closed=raise_if_closed)


class ManiSkillEnv(ManiSkillWrapper):
    """A registered crl task (see :mod:`crl.envs.tasks`) built on the CPU simulator.

    Args:
        task: a short task name (``"PickCube"``, ``"StackCube"``, ``"PushCube"``,
            ``"PegInsertionSide"``, ``"TwoRobotPickCube"``, ``"TwoRobotStackCube"``) or a TaskSpec.

    Keyword Args:
        obs_mode: ``"rgb"`` (cameras + proprio) or ``"state"`` (ManiSkill's privileged state vector).
        image_size: camera resolution, an int or ``(height, width)``.
        cameras, control_mode, max_episode_steps, robot_uids, instruction, camera_views, proprio:
            override the task's registered settings (see :class:`crl.envs.tasks.TaskSpec`);
            ``instruction`` may be a sequence, which the episodes take in turn.
        reward_mode: ManiSkill reward (``"sparse"``, ``"dense"``, ``"normalized_dense"``);
            ``None`` keeps ManiSkill's default.
        shader: camera shader; ``"minimal"`` is the fastest on the CPU renderer.
        render_size: side in pixels of the human-view camera (:meth:`render_human_view`, videos);
            ``None`` keeps the task's (512 for most ManiSkill tasks).
        env_kwargs: extra ``gym.make`` arguments.

    Example:
        >>> env = ManiSkillEnv("PickCube", image_size=64)
        >>> td = env.rollout(5)
        >>> td["observation", "image", "base_camera"].shape, td["language_instruction"][0]
        (torch.Size([5, 3, 64, 64]), 'pick up the red cube and move it to the goal')
    """

    def __init__(
        self,
        task: str | TaskSpec = "PickCube",
        *,
        obs_mode: str = "rgb",
        image_size: int | Sequence[int] = 128,
        cameras: Sequence[str] | None = None,
        control_mode: str | None = None,
        max_episode_steps: int | None = None,
        robot_uids: str | Sequence[str] | None = None,
        instruction: str | Sequence[str] | None = None,
        camera_views: dict | None = None,
        proprio: Sequence[str] | None = None,
        reward_mode: str | None = None,
        shader: str = "minimal",
        render_size: int | None = 256,
        ignore_terminations: bool = False,
        env_kwargs: dict[str, Any] | None = None,
        **kwargs,
    ):
        phrasings = None if instruction is None or isinstance(instruction, str) else tuple(instruction)
        if phrasings is not None and not phrasings:
            raise ValueError("instruction=[]: expected a string or a non-empty sequence of strings (None: the task's)")
        overrides = dict(
            cameras=cameras,
            control_mode=control_mode,
            max_episode_steps=max_episode_steps,
            robot_uids=robot_uids,
            instruction=phrasings[0] if phrasings else instruction,  # the spec's: the first episode's
            camera_views=camera_views,
            proprio=proprio,
        )
        overrides = {k: v for k, v in overrides.items() if v is not None}
        spec = task if isinstance(task, TaskSpec) else get_task(task)
        self.task = spec.with_overrides(**overrides) if overrides else spec
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode={obs_mode!r} is not supported; expected one of {OBS_MODES}")
        height, width = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        if min(height, width) < 16:
            raise ValueError(f"image_size={image_size!r} is too small; expected at least 16 pixels per side")
        if self.task.max_episode_steps <= 0:
            raise ValueError(f"max_episode_steps={self.task.max_episode_steps} must be positive")
        self.image_size = (int(height), int(width))
        if render_size is not None and not 16 <= int(render_size) <= 2048:
            raise ValueError(f"render_size={render_size!r} must be between 16 and 2048 pixels (or None: the task's)")
        self._make_kwargs = dict(
            obs_mode=obs_mode,
            control_mode=self.task.control_mode,
            max_episode_steps=self.task.max_episode_steps,
            robot_uids=self.task.robot_uids,
            sensor_configs=dict(width=int(width), height=int(height), shader_pack=shader, **_sensor_views(self.task.camera_views)),
            sim_backend="physx_cpu",
            render_backend="cpu",
            num_envs=1,
            **({"human_render_camera_configs": dict(width=int(render_size), height=int(render_size))} if render_size else {}),
            **({"reward_mode": reward_mode} if reward_mode is not None else {}),
            **(env_kwargs or {}),
        )
        super().__init__(
            env=None,
            instruction=phrasings or self.task.instruction,
            cameras=self.task.cameras if obs_mode == "rgb" else (),
            proprio=self.task.proprio if obs_mode == "rgb" else None,  # "state": ManiSkill's flat vector
            ignore_terminations=ignore_terminations,
            **kwargs,
        )

    def _check_kwargs(self, kwargs: dict) -> None:
        pass

    def _build_env(self, **kwargs):
        if not _has_maniskill:
            raise ImportError("mani_skill is not installed: run `make setup` (pip install mani-skill)")
        configure_vulkan()
        import gymnasium as gym

        from crl.envs.registered import register_tasks

        register_tasks()  # ManiSkill's tasks and crl's
        viewed = {c: v for c, v in self.task.camera_views.items() if v}
        if viewed:  # any the scene does not mount is added to it (or refused, naming what its view lacks)
            return gym.make(with_static_cameras(self.task.env_id, viewed), **self._make_kwargs)
        return gym.make(self.task.env_id, **self._make_kwargs)


def make_env(task: str | TaskSpec = "PickCube", *, num_envs: int = 1, **kwargs) -> EnvBase:
    """One ``ManiSkillEnv``, or ``num_envs`` of them in spawned processes (``ParallelEnv``).

    Keyword arguments go to :class:`ManiSkillEnv`. Seeding a ParallelEnv with ``s`` seeds its
    first worker with ``s`` and the others with seeds TorchRL derives from it, deterministically.

    Example:
        >>> env = make_env("PickCube", num_envs=2, image_size=64)
        >>> env.rollout(4).batch_size
        torch.Size([2, 4])
    """
    if num_envs < 1:
        raise ValueError(f"num_envs={num_envs} must be >= 1")
    if num_envs == 1:
        return ManiSkillEnv(task, **kwargs)
    # The CPU simulator allows one env per process; forked workers hang, spawned ones work.
    return ParallelEnv(num_envs, partial(ManiSkillEnv, task, **kwargs), mp_start_method="spawn")


def with_static_cameras(env_id: str, views: dict[str, dict]):
    """The gym spec of ManiSkill's ``env_id`` whose env class adds a static camera (world frame, looking from
    ``eye`` at ``target`` with ``fov``) for each of ``views`` that its scene and robot do not mount; the views of
    the cameras they do mount are left to ``sensor_configs``. An unmounted camera whose view lacks one of the
    three is a ``ValueError`` at construction. The scene, its state and the spec's id are the task's, so recorded
    trajectories render in it and the task's subgoals and experts apply."""
    import dataclasses

    import gymnasium as gym
    from mani_skill.utils.registration import REGISTERED_ENVS, EnvSpec

    registered = REGISTERED_ENVS[env_id]
    cameras = tuple((c, *(tuple(v[k]) if isinstance(v.get(k), list) else v.get(k) for k in VIEW_FIELDS)) for c, v in views.items())
    cls = _class_with_cameras(registered.cls, cameras)
    spec = EnvSpec(env_id, cls, registered.max_episode_steps, registered.asset_download_ids, registered.default_kwargs)
    return dataclasses.replace(gym.spec(env_id), entry_point=spec.make)


_CLASSES_WITH_CAMERAS: dict = {}


def _class_with_cameras(cls: type, cameras: tuple):
    """``cls`` with ``cameras`` (``(name, fov, eye, target)``, ``None`` where not given) among its default sensors
    where it has no camera of that name; one class per ``(cls, cameras)`` in a process."""
    if (cls, cameras) in _CLASSES_WITH_CAMERAS:
        return _CLASSES_WITH_CAMERAS[cls, cameras]
    from mani_skill.sensors.camera import CameraConfig, parse_camera_configs
    from mani_skill.utils import sapien_utils

    class WithCameras(cls):
        @property
        def _default_sensor_configs(self):
            configs = parse_camera_configs(super()._default_sensor_configs)
            mounted = set(configs) | set(parse_camera_configs(getattr(self.agent, "_sensor_configs", [])))
            for name, *view in cameras:
                if name in mounted:
                    continue
                missing = [k for k, v in zip(VIEW_FIELDS, view) if v is None]
                if missing:
                    raise ValueError(f"camera {name!r} is none of the cameras {cls.__name__} "
                                     f"mounts ({sorted(mounted)}); to add it as a static camera its view needs "
                                     f"{list(VIEW_FIELDS)}, it lacks {missing}")
                fov, eye, target = view  # width, height and shader come from sensor_configs, as for the task's own
                configs[name] = CameraConfig(name, sapien_utils.look_at(eye, target), 128, 128, fov)
            return configs

    WithCameras.__name__ = WithCameras.__qualname__ = f"{cls.__name__}WithCameras"
    _CLASSES_WITH_CAMERAS[cls, cameras] = WithCameras
    return WithCameras


def _sensor_views(views: dict) -> dict:
    """crl camera views -> ManiSkill per-camera ``sensor_configs`` entries (fov, look-at pose)."""
    out = {}
    for camera, view in views.items():
        entry = {}
        if "fov" in view:
            entry["fov"] = view["fov"]
        if "eye" in view:
            configure_vulkan()  # before SAPIEN is first imported
            from mani_skill.utils import sapien_utils

            entry["pose"] = sapien_utils.look_at(view["eye"], view["target"])
        out[camera] = entry
    return out


def select_state_entries(layout: Sequence[tuple[str, ...]], names: Sequence[str] | None) -> list[tuple[str, ...]]:
    """The paths of ``layout`` whose last part is in ``names`` (``None``: all), in layout order.

    A name selects the entry for every arm that has it (``qpos`` of ``panda-0`` and ``panda-1``).

    Example:
        >>> select_state_entries([("agent", "qpos"), ("agent", "qvel"), ("extra", "tcp_pose")], ["tcp_pose", "qpos"])
        [('agent', 'qpos'), ('extra', 'tcp_pose')]
    """
    if names is None:
        return list(layout)
    available = list(dict.fromkeys(path[-1] for path in layout))
    unknown = [n for n in names if n not in available]
    if unknown:
        raise ValueError(f"proprio names unknown state entr(y/ies) {unknown}; this env observes {available}")
    return [path for path in layout if path[-1] in set(names)]


def _leaf(tree, path: tuple[str, ...]):
    for name in path:
        tree = tree[name]
    return tree


def _leaf_paths(obs: dict) -> list[tuple[str, ...]]:
    """The ``(group, ..., name)`` paths of the entries ``_read_state`` concatenates, in order."""

    def walk(tree, prefix):
        for name, value in tree.items():
            if isinstance(value, dict):
                yield from walk(value, (*prefix, name))
            else:
                yield (*prefix, name)

    return [*walk(obs["agent"], ("agent",)), *walk(obs.get("extra", {}), ("extra",))]


def _as_flag(value) -> torch.Tensor:
    return torch.as_tensor(value, dtype=torch.bool).reshape(-1)[:1].reshape(1)


def env_from_config(cfg) -> EnvBase:
    """Build the env an ``env`` config group describes (``env=<Name>``: ``configs/env/task.yaml`` with its id, :mod:`crl.envs.configs`).

    ``id`` names the task, ``num_envs`` the processes; every other non-null field is a
    :class:`ManiSkillEnv` argument.

    Example:
        >>> env = env_from_config({"id": "PickCube", "num_envs": 1, "image_size": 64, "cameras": None})
    """
    from omegaconf import DictConfig, OmegaConf

    fields = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
    if "id" not in fields:
        raise KeyError(f"env config needs an 'id' naming the task; got keys {sorted(fields)}")
    task = fields.pop("id")
    num_envs = int(fields.pop("num_envs", 1))
    kwargs = {k: v for k, v in fields.items() if v is not None}
    return make_env(task, num_envs=num_envs, **kwargs)
