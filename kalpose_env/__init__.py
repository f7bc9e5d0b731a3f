"""KalPose environment package: importing it registers ``KalPose-v0`` and ``KalPoseResidual-v0``
(the same task with a residual action and a normalised observation, :mod:`kalpose_env.rl_wrappers`);
safe to import twice."""

from gymnasium.envs.registration import register, registry

from kalpose_env.geometry import POSE_DIM, POSE_FIELDS, angle_diff, heading_flip, wrap_angle
from kalpose_env.scenarios import SCENARIOS
from kalpose_env.windows import WindowsDataset, build_windows

ENV_ID = "KalPose-v0"
RESIDUAL_ENV_ID = "KalPoseResidual-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="kalpose_env.env:KalPoseEnv")
if RESIDUAL_ENV_ID not in registry:
    register(id=RESIDUAL_ENV_ID, entry_point="kalpose_env.rl_wrappers:make_rl_env")

__all__ = [
    "ENV_ID",
    "POSE_DIM",
    "POSE_FIELDS",
    "RESIDUAL_ENV_ID",
    "SCENARIOS",
    "WindowsDataset",
    "angle_diff",
    "build_windows",
    "heading_flip",
    "wrap_angle",
]
