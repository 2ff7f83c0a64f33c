"""sbi_grasp/reach: an arm, verified IK, collision-free paths and a reachability-aware planner."""

from sbi_grasp.reach.arm import ArmSpec, ArmWorld, kuka_iiwa, panda_arm
from sbi_grasp.reach.ik import IKResult, flip_grasp, solve_ik
from sbi_grasp.reach.path import PathResult, approach_path, edge_free, interpolate, plan_path
from sbi_grasp.reach.planner import GraspMotion, ReachablePlanner, grasp_motion

__all__ = [
    "ArmSpec",
    "ArmWorld",
    "panda_arm",
    "kuka_iiwa",
    "IKResult",
    "solve_ik",
    "flip_grasp",
    "PathResult",
    "plan_path",
    "approach_path",
    "edge_free",
    "interpolate",
    "GraspMotion",
    "grasp_motion",
    "ReachablePlanner",
]
