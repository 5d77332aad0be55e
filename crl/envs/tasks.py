"""The task registry: short names (``env=<Name>``, one Hydra option each: :mod:`crl.envs.configs`) -> ManiSkill settings.

Each task carries what a VLA needs and ManiSkill does not say: a natural-language instruction, the
control mode the policy predicts in, an episode limit long enough for a motion-planned demo to
finish, and which cameras to render.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

__all__ = ["TaskSpec", "TASKS", "SUITES", "INSTRUCTION_SETS", "COLORS", "COLOR_RGBA", "COLOR_TASK_VERSION", "STACK_PAIRS", "get_task", "get_suite",
           "is_suite", "color_tasks", "normalise_camera_views", "is_full_view"]

#: the phrasing sets a task keeps: the ones trained on, and paraphrases kept for evaluation only
INSTRUCTION_SETS = ("train", "heldout")

#: PickCube's base camera aimed at the cube's spawn area with a narrower field of view. ManiSkill's
#: default view (fov 90 degrees, aimed 10 cm behind the spawn area) shows the 4 cm cube as ~2 px at
#: 64 px; this one as ~5 px, for no extra rendering or model cost. The gripper, the table and the
#: whole spawn area stay in view; the goal (not rendered by ManiSkill) is in the proprio state.
PICK_CUBE_VIEW = {"base_camera": {"fov": 0.9, "eye": [0.3, 0.0, 0.6], "target": [0.0, 0.0, 0.05]}}

#: PickCube's proprio without the joint velocities. Motion-planned demos move smoothly, so qvel
#: predicts the next action without looking at the cube: with it a BC policy learnt the demos'
#: timing and went where the cube was not (4% held-out); without it, 13% at the same 4000 steps
#: and 96% at 10,000 (docs/experiments/2026-12-25-behaviour-cloning-record.md, "Measured"), though its training loss is twice as high.
NO_VELOCITY = ("qpos", "is_grasped", "tcp_pose", "goal_pos")

#: PushCube's base camera in front of the table, looking back at the robot. From above (ManiSkill's
#: view and PICK_CUBE_VIEW) the gripper hides the blue cube at reset on some seeds (1,000,000 and
#: 1,000,003) and PICK_CUBE_VIEW cuts off goals beyond x = 0.2; from here the cube is never under the
#: gripper, and blue pixels at 64 px on seeds 1,000,000-1,000,007 are 35-54 against 12-24 from ManiSkill's
#: view. The farthest goal centre (x = 0.3, y = +-0.1) projects inside the frame (0.9 of the half-height).
#: The goal is only in the image: PushCube has no goal_pos in rgb observation mode.
PUSH_CUBE_VIEW = {"base_camera": {"fov": 0.75, "eye": [0.45, 0.0, 0.45], "target": [0.1, 0.0, 0.0]}}


#: The two-arm tasks' wide view, between the arms' bases and closer than ManiSkill's (1.2 m away,
#: fov 90 degrees: the 4 cm cube is ~1 px at 64 px; here ~4 px). Both spawn areas (y -0.2 to -0.1 and
#: +0.1 to +0.2), the hand-over line (y = 0) and TwoRobotPickCube's whole goal volume (up to 32 cm above
#: the table) project inside the frame (within 0.8 of its half-width and -0.45..0.7 of its half-height).
#: Its elevation is low (26 degrees): a cube's x (depth) moves it by ~1 px. No task uses it now: it is the
#: baseline the two views below were measured against.
TWO_ROBOT_VIEW = {"base_camera": {"fov": 0.9, "eye": [0.6, 0.0, 0.45], "target": [0.0, 0.0, 0.15]}}

#: TwoRobotPickCube's base camera: PickCube's geometry (61 degrees down, ~0.65 m away) over the cube's
#: spawn area and the hand-over line (y -0.28..+0.14 in frame). With TWO_ROBOT_VIEW the default run reached
#: 0% held-out (25% on demo seeds), its arm descending in front of or behind the cube (the x error a
#: low camera cannot show). Red pixels at 64 px, seeds 1,000,000-1,000,002: 46-58 at reset and 13-18 at the
#: hand-over here, 19-21 and 2 there. The goal leaves the frame: it is in the proprio (goal_pos).
TWO_ROBOT_PICK_CUBE_VIEW = {"base_camera": {"fov": 0.6, "eye": [0.3, -0.07, 0.6], "target": [0.0, -0.07, 0.02]}}


#: TwoRobotStackCube's base camera: from above the table's centre line (66 degrees down, ~0.64 m away)
#: over both cubes' spawn areas (y -0.2..-0.1 and +0.1..+0.2) and the target (y = -0.1), arms in view.
#: Cube pixels at 64 px (expert episodes, seeds 1,000,000-1,000,002, at reset): blue 41-48 and green
#: 39-48 here, 20-26 and 21-29 in TWO_ROBOT_VIEW, whose upper half is the wall behind the table.
TWO_ROBOT_STACK_CUBE_VIEW = {"base_camera": {"fov": 0.7, "eye": [0.3, -0.02, 0.6], "target": [0.0, -0.02, 0.02]}}

#: PegInsertionSide's base camera in front of the table, looking back at the robot from 0.8 m. ManiSkill's
#: (at y = -0.3, looking along the hole's axis from above the peg's spawn area, fov 90 degrees) has the
#: peg under the camera or out of the frame on some seeds (1,000,000, 1,000,002 at reset) and the box ~12 px
#: wide at 64 px; from here the peg's whole spawn area (centres x -0.1..0.1, y -0.3..0) and the box's face with
#: the hole (y 0.075..0.315, up to 0.25 m high) project within 0.9 of the half-width, the arm in view.
#: The hole's axis runs across the image: the insertion's height error shows, its depth error does not.
PEG_INSERTION_VIEW = {"base_camera": {"fov": 1.15, "eye": [0.6, -0.03, 0.55], "target": [0.0, -0.03, 0.1]}}

#: A second, static camera crl adds to PegInsertionSide's scene (``env.cameras=[base_camera, hole_camera]``): low
#: (at the hole's height, so the hand above the peg projects above the hole, not onto it), beside the peg's path,
#: aimed at the box's spawn area (x -0.05..0.05, y 0.2..0.4, yaw 90 +- 22.5 degrees) with a narrow field of view.
#: The hole's opening at 128 px over 100 held-out scenes (``experiments/peg_hole_view.py``, geometry at reset):
#: median 14.4 px across (10% of scenes under 10.3), in frame in all; the front view PEG_INSERTION_VIEW 2.0
#: (under 0.1 in 10%: edge-on or hidden); a candidate from higher up (0.45, -0.05, 0.2) 9.8 (4.9)
#: (``benchmarks/results/peg_hole_view.{json,md}``).
#: It costs 70 against 54 ms per env step at 128 px (``benchmarks/camera_cost.py --task PegInsertionSide``).
#: Trained on beside the front view (128 px, 4,000 steps): 2% held-out, grasped 32%, pre-inserted 4%, level with the
#: wrist camera's 2 / 38 / 5% (``benchmarks/results/bc-PegInsertionSide-128px-{hole,wrist}-4000.json``):
#: opt-in, not the default, until a longer run shows a gain.
PEG_HOLE_VIEW = {"hole_camera": {"fov": 0.6, "eye": [0.3, -0.1, 0.1], "target": [0.0, 0.3, 0.08]}}


#: the fields of a camera view; a camera crl adds to a scene needs all of them
VIEW_FIELDS = ("fov", "eye", "target")


def is_full_view(view: Mapping) -> bool:
    """Whether ``view`` places a camera on its own (fov, eye and target), as a camera crl adds to a scene needs."""
    return all(view.get(name) is not None for name in VIEW_FIELDS)


def normalise_camera_views(views: Mapping[str, Mapping] | None, cameras) -> dict:
    """``views`` checked and in one canonical form (floats, lists), so equal views compare and
    hash equal in cache keys. Unknown cameras or fields are errors naming what is expected."""
    out = {}
    for camera, view in dict(views or {}).items():
        if camera not in cameras:
            raise ValueError(f"camera_views names camera {camera!r}; the task renders {list(cameras)}")
        view = dict(view)
        unknown = sorted(set(view) - {"fov", "eye", "target"})
        if unknown:
            raise ValueError(f"camera_views[{camera!r}] has unknown field(s) {unknown}; expected fov, eye, target")
        if ("eye" in view) != ("target" in view):
            raise ValueError(f"camera_views[{camera!r}] needs both eye and target (the camera looks from eye at target)")
        clean = {}
        if view.get("fov") is not None:
            fov = float(view["fov"])
            if not 0 < fov < 3.14:
                raise ValueError(f"camera_views[{camera!r}].fov={fov} must be in (0, pi) radians")
            clean["fov"] = fov
        for name in ("eye", "target"):
            if view.get(name) is not None:
                point = [float(v) for v in view[name]]
                if len(point) != 3:
                    raise ValueError(f"camera_views[{camera!r}].{name}={view[name]} must be 3 numbers [x, y, z]")
                clean[name] = point
        out[camera] = clean
    return out


@dataclass(frozen=True)
class TaskSpec:
    """How crl runs one ManiSkill task.

    Args:
        env_id: the ManiSkill gym id, e.g. ``"PickCube-v1"``.
        instruction: the language instruction given to the policy.
        control_mode: ManiSkill controller. ``pd_ee_delta_pos`` (end-effector position deltas and
            the gripper, 4 numbers per arm) is the default: a reference BC policy measured on this
            machine reached 96% on PickCube with it and 34-38% with ``pd_ee_delta_pose``
            (``shared/MANISKILL_CPU.md``), and ManiSkill's own baselines use it.
        max_episode_steps: episode limit. ManiSkill's baselines' values, longer than the registered
            limits (PickCube registers 50, shorter than its ~75-step motion-planned demos).
        cameras: the cameras exposed under ``("observation", "image")``, in this order.
        robot_uids: ManiSkill robot(s). ``"panda"`` has no wrist camera; ``"panda_wristcam"``
            adds ``hand_camera`` at ~50 ms per frame on the CPU renderer.
        num_agents: arms in the scene; the bimanual tasks flatten their per-agent action dict.
        camera_views: per-camera view changes, ``{camera: {"fov": radians, "eye": [x, y, z],
            "target": [x, y, z]}}`` (eye and target together); empty keeps ManiSkill's cameras. A camera
            of ``cameras`` the scene does not mount is added to it, static, where its view has all three.
        added_cameras: views (fov, eye and target each) of cameras crl can add to the scene, rendered where
            ``cameras`` names them (``env.cameras=[base_camera, hole_camera]``); the fields ``camera_views`` gives
            for one replace its own (``{hole_camera: {fov: 0.9}}`` widens it).
        proprio: names of the ManiSkill observation entries (``agent`` and ``extra`` groups, e.g.
            ``qpos``, ``qvel``, ``tcp_pose``, ``goal_pos``, ``is_grasped``) concatenated into
            ``("observation", "state")``, kept in ManiSkill's order; ``None``: all of them.
        demo_source: where ``scripts/bc.py`` takes demos from by default (``data.source``):
            ``"planner"`` (ManiSkill's motion planner + conversion) or ``"expert"`` (crl's scripted
            expert, :mod:`crl.experts`), chosen per task by measured BC success.
        paraphrases: more training phrasings of ``instruction`` (demo episodes take them in turn).
        heldout_instructions: phrasings never trained on (other verbs, word order, synonyms),
            for evaluation with ``instructions=heldout``; disjoint from the training ones.
        train_steps: the default run's training steps (``train.steps: null`` in ``configs/bc.yaml``;
            a suite trains for the longest of its tasks').
        num_demos: the default run's demos (``data.num_demos: null``; a suite takes each of its
            tasks' own, so a suite of six colour tasks trains on six times one task's count).
        replan_interval: steps of each predicted chunk executed before the policy plans again, when
            ``train.replan_interval`` (and ``scripts/rollout_eval.py``'s ``replan_interval``) is null;
            ``None``: the whole chunk (OpenVLA-OFT's open-loop chunks; 8 of 8 beat 4 of 8 on PickCube).

    The two-robot tasks register ``panda_wristcam`` arms only; crl defaults them to ``panda``
    (same kinematics, no wrist cameras to render: ~3x faster on the CPU renderer). Override
    ``robot_uids`` for the wrist cameras.
    """

    env_id: str
    instruction: str
    control_mode: str = "pd_ee_delta_pos"
    max_episode_steps: int = 100
    cameras: tuple[str, ...] = ("base_camera",)
    robot_uids: str | tuple[str, ...] = "panda"
    num_agents: int = 1
    camera_views: Mapping[str, Mapping] = field(default_factory=dict)
    added_cameras: Mapping[str, Mapping] = field(default_factory=dict)
    proprio: tuple[str, ...] | None = None
    demo_source: str = "planner"
    paraphrases: tuple[str, ...] = ()
    heldout_instructions: tuple[str, ...] = ()
    train_steps: int = 6000
    num_demos: int = 400
    replan_interval: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "added_cameras", normalise_camera_views(self.added_cameras, tuple(self.added_cameras)))
        for camera, view in self.added_cameras.items():
            if not is_full_view(view):
                raise ValueError(f"added_cameras[{camera!r}]={view} must give {list(VIEW_FIELDS)}: a camera crl adds has no "
                                 "view of its own to change")
        views = dict(self.camera_views)
        for camera in self.cameras:  # an added camera rendered: its view, with what camera_views changes of it
            if camera in self.added_cameras:
                views[camera] = {**self.added_cameras[camera], **(views.get(camera) or {})}
        object.__setattr__(self, "camera_views", normalise_camera_views(views, self.cameras))
        for name in ("paraphrases", "heldout_instructions"):
            value = getattr(self, name)
            if isinstance(value, str) or not all(isinstance(t, str) and t.strip() for t in value):
                raise ValueError(f"{name}={value!r} must be a list of non-empty instruction strings")
            object.__setattr__(self, name, tuple(value))
        if self.proprio is not None:
            if isinstance(self.proprio, str) or not all(isinstance(n, str) for n in self.proprio):
                raise ValueError(f"proprio={self.proprio!r} must be a list of state entry names, e.g. ['qpos', 'tcp_pose']")
            object.__setattr__(self, "proprio", tuple(self.proprio))

    @property
    def instructions(self) -> tuple[str, ...]:
        """The training phrasings: ``instruction`` first, then ``paraphrases``."""
        return (self.instruction, *self.paraphrases)

    def phrasings(self, which: str = "train") -> tuple[str, ...]:
        """``"train"``: :attr:`instructions`; ``"heldout"``: :attr:`heldout_instructions`."""
        if which not in INSTRUCTION_SETS:
            raise ValueError(f"instructions={which!r}; expected one of {list(INSTRUCTION_SETS)}")
        if which == "heldout":
            if not self.heldout_instructions:
                raise ValueError(f"{self.env_id} has no held-out instructions (TaskSpec.heldout_instructions)")
            return self.heldout_instructions
        return self.instructions

    def with_overrides(self, **overrides) -> TaskSpec:
        """A copy with some fields replaced; unknown field names are an error."""
        known = set(self.__dataclass_fields__)
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown task setting(s) {unknown}; expected some of {sorted(known)}")
        if "cameras" in overrides:
            overrides["cameras"] = tuple(overrides["cameras"])
            if "camera_views" not in overrides:  # keep the views of the cameras still rendered
                overrides["camera_views"] = {c: v for c, v in self.camera_views.items() if c in overrides["cameras"]}
        if isinstance(overrides.get("robot_uids"), list):
            overrides["robot_uids"] = tuple(overrides["robot_uids"])
        return replace(self, **overrides)


TASKS: dict[str, TaskSpec] = {
    "PickCube": TaskSpec(
        env_id="PickCube-v1",
        instruction="pick up the red cube and move it to the goal",
        max_episode_steps=100,
        camera_views=PICK_CUBE_VIEW,
        proprio=NO_VELOCITY,
        # 96% held-out against the planner's 83% at 400 demos x 6000 steps, data in 1.9 min against
        # 13.3 (docs/experts.md)
        demo_source="expert",
    ),
    "StackCube": TaskSpec(
        env_id="StackCube-v1",
        instruction="stack the red cube on top of the green cube",
        # the expert's demos take 45 steps (benchmarks/expert.py); the planner's ~107 needed 200,
        # and a failing episode ran all of them (2.3 min per 20-episode evaluation)
        max_episode_steps=100,
        # both cubes spawn where PickCube's does: in ManiSkill's view the green cube is 4-7 px at
        # 64 px, in this one 11-30 px
        camera_views=PICK_CUBE_VIEW,
        proprio=("qpos", "tcp_pose"),  # no qvel, as PickCube (StackCube has no is_grasped / goal_pos)
        demo_source="expert",
        # 6,000 steps: 65% held-out, ~68 min clean (benchmarks/results/correction-StackCube.json, bc); 5,000 (the
        # x0.1 decay at 3,333): 63% in 53 min from nothing (bc-StackCube.json), 47% (correction-StackCube-default.json,
        # bc); 10,000-10,427 on a ~2x faster machine: 76% (seed 0, correction-StackCube-default.json, bc_longer) and
        # 71% in 37.7 min from nothing (seed 1, bc-StackCube-10000-seed1.json)
        # (docs/experiments/2026-12-25-behaviour-cloning-record.md, "StackCube with its recipe")
        train_steps=10000,
    ),
    "PushCube": TaskSpec(
        env_id="PushCube-v1",
        instruction="push the blue cube to the red and white target",
        # ManiSkill registers 50; the expert's demos take 21.5 steps (benchmarks/expert.py), the
        # planner's ~60 needed 100, and a failing episode ran all of them
        max_episode_steps=50,
        camera_views=PUSH_CUBE_VIEW,
        proprio=("qpos", "tcp_pose"),  # no qvel, as PickCube; rgb mode has no goal_pos
        demo_source="expert",
    ),
    "PegInsertionSide": TaskSpec(
        env_id="PegInsertionSide-v1",
        instruction="pick up the peg and insert its orange end into the hole in the box",
        # the expert's episodes take 72 steps on average, 105 at most on seeds 1,000,000-1,000,004 and
        # 143 at most over the default run's 400 demos (p95: 97); ManiSkill's baselines use 300, and a
        # failing episode ran all of them
        max_episode_steps=150,
        # ManiSkill registers panda_wristcam only; its hand camera costs 270 ms per step on the CPU
        # renderer (389 against 116 ms per step with the base camera alone, 40 without rendering),
        # which would make a 100-episode evaluation of a failing policy ~30 min
        robot_uids="panda",
        camera_views=PEG_INSERTION_VIEW,
        added_cameras=PEG_HOLE_VIEW,
        proprio=("qpos", "tcp_pose"),  # no qvel, as PickCube; rgb mode has no peg or hole pose
        # the peg must be turned to the hole: position-only control cannot, and ManiSkill's
        # conversion of the motion-planned demos to pd_ee_delta_pos failed for 6 of 6 (4 of 6
        # converted to pd_ee_delta_pose)
        control_mode="pd_ee_delta_pose",
        demo_source="expert",  # crl/experts/peg.py acts in pd_ee_delta_pose itself: no conversion to fail
    ),
    "TwoRobotPickCube": TaskSpec(
        # ManiSkill's TwoRobotPickCube-v1 with the goal observed (crl/envs/registered.py): from pixels
        # the goal is otherwise unknown (a hidden sphere, observed only in state modes)
        env_id="TwoRobotPickCubeGoal-v1",
        instruction="with both arms, bring the red cube to the goal",
        max_episode_steps=100,  # the expert's demos take ~40 steps
        robot_uids=("panda", "panda"),
        num_agents=2,
        camera_views=TWO_ROBOT_PICK_CUBE_VIEW,
        proprio=("qpos", "left_arm_tcp", "right_arm_tcp", "goal_pos"),  # no qvel, as PickCube
        demo_source="expert",  # ManiSkill has no motion-planning solution for any two-robot task
    ),
    "TwoRobotStackCube": TaskSpec(
        env_id="TwoRobotStackCube-v1",
        instruction="with both arms, place the green cube on the target and stack the blue cube on it",
        max_episode_steps=100,  # the expert's demos take 74-82 steps
        robot_uids=("panda", "panda"),
        num_agents=2,
        # the cubes spawn at y -0.15 and +0.15 and the target lies at y = -0.1: a view from above the
        # whole scene (ManiSkill's is PickCube's default, aimed behind the scene)
        camera_views=TWO_ROBOT_STACK_CUBE_VIEW,
        proprio=("qpos", "left_arm_tcp", "right_arm_tcp"),  # no qvel; the target is in the image
        demo_source="expert",  # ManiSkill has no motion-planning solution for any two-robot task
        # 6,000 steps learnt the right arm's phase only: 5% held-out (benchmarks/results/bc-TwoRobotStackCube.json);
        # 10,000 (the x0.1 decay at 6,667): 18%, the left arm's grasp 29% -> 56%, in 58.5 min from nothing at ~4.2
        # steps/s (bc-TwoRobotStackCube-10000.json); 15,000: 21%, within noise, for ~23 min more
        # (bc-TwoRobotStackCube-15000.json; docs/experiments/2026-12-25-behaviour-cloning-record.md, "Two arms")
        train_steps=10000,
        # 800 demos (bc-TwoRobotStackCube-800demos.json): 23% against 400's 18%, every subgoal up (green placed
        # 53 -> 64%, blue grasped 56 -> 68%), 57.2 min from nothing (data 11.5: +4.7; the same 10,000 steps): more
        # placing examples help
        num_demos=800,
        # re-planning every 4 steps of the 8-step chunk (the 800-demo policy, the same 100 held-out seeds): 35%
        # against 23% for whole chunks, the stack 23 -> 36%: the placing and stacking need feedback within a chunk
        # (docs/experiments/2026-12-25-behaviour-cloning-record.md, "Two arms")
        replan_interval=4,
    ),
}


#: -- The colour suite (crl/envs/color_cubes.py): four coloured cubes, only the instruction names the one
#: to pick (or the two to stack). Colour names here, RGBA there.
COLORS = ("red", "green", "blue", "yellow")
#: colour name -> the cube's RGBA (linear). Distinct in hue at 64 px under the CPU renderer's lighting.
COLOR_RGBA = {
    "red": (1.0, 0.0, 0.0, 1.0),
    "green": (0.0, 1.0, 0.0, 1.0),
    "blue": (0.0, 0.2, 1.0, 1.0),
    "yellow": (1.0, 0.85, 0.0, 1.0),
}
assert tuple(COLOR_RGBA) == COLORS
#: the colour tasks' ManiSkill version: v2 (every cube shown, placed by the seed alone, so
#: one seed is one scene under every instruction); v1 drew three colours per task. Demo caches of a task
#: whose id is not ``-v1`` are keyed by it, so v1's caches are never read for v2.
COLOR_TASK_VERSION = "v2"
#: ``(top, base)`` of the stacking tasks
STACK_PAIRS = (("red", "yellow"), ("blue", "green"))
#: held-out colour words: never in a training phrasing
COLOR_SYNONYMS = {"red": "crimson", "green": "emerald", "blue": "azure", "yellow": "golden"}
#: training-only colour words (``curriculum.synonym_share``, :class:`crl.data.instructions.InstructionSynonyms`):
#: disjoint from the held-out ones above and from every word of a held-out phrasing
COLOR_TRAIN_SYNONYMS = {"red": ("scarlet", "ruby", "cherry"), "green": ("lime", "jade", "mint"),
                        "blue": ("navy", "cobalt", "sapphire"), "yellow": ("amber", "lemon", "canary")}
#: the colour tasks' proprio: no is_grasped (it would say which cube is held), goal_pos in both families
COLOR_PROPRIO = ("qpos", "tcp_pose", "goal_pos")


def _title(word: str) -> str:
    return word[0].upper() + word[1:]


def color_tasks() -> dict[str, tuple[str, ...]]:
    """crl task name -> the colours it names, e.g. ``"PickBlueCube": ("blue",)`` (the cube to pick) and
    ``"StackRedOnYellow": ("red", "yellow")`` (top, then base). Each one's ManiSkill id is
    ``<name>-<COLOR_TASK_VERSION>``."""
    return {**{f"Pick{_title(c)}Cube": (c,) for c in COLORS},
            **{f"Stack{_title(a)}On{_title(b)}": (a, b) for a, b in STACK_PAIRS}}


def _color_tasks() -> dict[str, TaskSpec]:
    # 150 demos each: the suite's default run trains on 900, i.e. 150 scenes under six instructions each; at 67 each
    # a policy rarely grasped anything (docs/experiments/2026-12-25-instruction-suite-record.md)
    shared = dict(max_episode_steps=100, camera_views=PICK_CUBE_VIEW, proprio=COLOR_PROPRIO, demo_source="expert", num_demos=150)
    tasks = {}
    for name, named in color_tasks().items():  # one list of names, here and in crl/envs/color_cubes.py
        if name.startswith("Pick"):
            (c,) = named
            phrasings = dict(instruction=f"pick up the {c} cube and move it to the goal",
                             paraphrases=(f"lift the {c} cube to the goal",),
                             heldout_instructions=(f"grab the {COLOR_SYNONYMS[c]} block and bring it to the target",
                                                   f"to the goal, carry the {c} box"))
        else:
            a, b = named
            phrasings = dict(instruction=f"stack the {a} cube on the {b} cube",
                             paraphrases=(f"put the {a} cube on top of the {b} cube",),
                             heldout_instructions=(f"place the {COLOR_SYNONYMS[a]} block onto the {COLOR_SYNONYMS[b]} one",
                                                   f"onto the {b} box, set the {a} box"))
        tasks[name] = TaskSpec(env_id=f"{name}-{COLOR_TASK_VERSION}", **phrasings, **shared)
    return tasks


TASKS.update(_color_tasks())

#: suite name -> its tasks; ``scripts/bc.py env=<suite>`` trains one policy on all of them
SUITES: dict[str, tuple[str, ...]] = {"ColorSuite": tuple(color_tasks())}


def is_suite(name: str) -> bool:
    return name in SUITES


def get_suite(name: str, tasks: Sequence[str] | None = None) -> tuple[str, ...]:
    """The task names of suite ``name`` (a task name gives itself alone); ``tasks`` picks some of
    a suite's tasks (each must belong to it), e.g. to train on a subset."""
    if name not in SUITES:
        get_task(name)  # an unknown name fails here, naming the known ones
        if tasks is not None:
            raise ValueError(f"env.tasks={list(tasks)} picks tasks of a suite; {name} is a task (suites: {sorted(SUITES)})")
        return (name,)
    if tasks is None:
        return SUITES[name]
    tasks = tuple(tasks)
    unknown = [t for t in tasks if t not in SUITES[name]]
    if not tasks or unknown:
        raise ValueError(f"env.tasks={list(tasks)}: expected some of {name}'s tasks {list(SUITES[name])}")
    return tasks


def get_task(name: str, **overrides) -> TaskSpec:
    """The registered task ``name``, with optional field overrides.

    Example:
        >>> get_task("PickCube").env_id
        'PickCube-v1'
        >>> get_task("PickCube", max_episode_steps=50).max_episode_steps
        50
    """
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known tasks: {sorted(TASKS)}, suites: {sorted(SUITES)}")
    return TASKS[name].with_overrides(**overrides) if overrides else TASKS[name]
