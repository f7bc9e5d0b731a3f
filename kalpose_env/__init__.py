"""KalPose environment package: importing it registers ``KalPose-v0`` (safe to import twice)."""

from gymnasium.envs.registration import register, registry

from kalpose_env.geometry import POSE_DIM, POSE_FIELDS, angle_diff, heading_flip, wrap_angle
from kalpose_env.windows import SCENARIOS, WindowsDataset, build_windows

ENV_ID = "KalPose-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="kalpose_env.env:KalPoseEnv")

__all__ = [
    "ENV_ID",
    "POSE_DIM",
    "POSE_FIELDS",
    "SCENARIOS",
    "WindowsDataset",
    "angle_diff",
    "build_windows",
    "heading_flip",
    "wrap_angle",
]
