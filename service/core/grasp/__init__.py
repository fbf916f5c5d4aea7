"""The CGrasp stage: MANO grasps of an object with a requested palm direction (CGrasp → RefineNet → polish)."""

from service.core.grasp.hand import HandSpec, hand_spec
from service.core.grasp.object import GraspObject, prepare_object
from service.core.grasp.pipeline import GraspSet, generate_grasps, grasp_metrics, warm_up
from service.core.grasp.polish import PolishConfig

__all__ = ["GraspObject", "GraspSet", "HandSpec", "PolishConfig", "generate_grasps", "grasp_metrics", "hand_spec",
           "prepare_object", "warm_up"]
