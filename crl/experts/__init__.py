"""Privileged experts: actions from the simulator's ground truth, from any state (demos and DAgger labels)."""

from crl.experts.bimanual import TwoRobotPickCubeExpert, TwoRobotStackCubeExpert
from crl.experts.labeller import ExpertLabeller, scene_state
from crl.experts.panda import EXPERT_CONTROL_MODE, PandaExpert, PickCubeExpert, PushCubeExpert, StackCubeExpert
from crl.experts.peg import PegInsertionSideExpert
from crl.experts.registry import EXPERTS, check_expert, has_expert, make_expert
from crl.experts.transform import ExpertLabels, ExpertMixer

__all__ = ["EXPERT_CONTROL_MODE", "ExpertLabeller", "PandaExpert", "PickCubeExpert", "PushCubeExpert", "StackCubeExpert",
           "PegInsertionSideExpert", "TwoRobotPickCubeExpert", "TwoRobotStackCubeExpert", "EXPERTS",
           "check_expert", "has_expert", "make_expert", "ExpertLabels", "ExpertMixer", "scene_state"]
