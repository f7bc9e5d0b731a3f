"""RL-tuned Kalman filters: a policy sets the noise of a model-based KF frame by frame.

* :mod:`agents.rl_tuned.tuner` — :class:`NoiseTuner`: observation features and one KF step with
  action-scaled Q and R (action 0 = the base filter ``kf-cv-tuned`` exactly).
* :mod:`agents.rl_tuned.env` — the ``KalPoseTuning-v0`` wrapper env (registered on import).
* :mod:`agents.rl_tuned.policies` — SB3 / torch policies and their model files.
* :mod:`agents.rl_tuned.agent` — the agents ``rl-ppo``, ``rl-recurrent-ppo``, ``rl-torchrl-ppo``
  (registered on import) with shipped models in ``agents/rl_models/``.

Training: ``kalpose tune-rl --algo ppo|recurrent-ppo|torchrl-ppo --scenario S`` (``train/rl_sb3.py``,
``train/rl_torchrl.py``).
"""

from typing import Final

from gymnasium.envs.registration import register, registry

from agents.rl_tuned.agent import RLState, RLTunedAgent, load_rl_agent, zero_agent
from agents.rl_tuned.agent import register as _register_agents
from agents.rl_tuned.env import KalPoseTuningEnv, make_tuning_env
from agents.rl_tuned.policies import ALGOS, MODELS_DIR, RecurrentActor, model_stem
from agents.rl_tuned.tuner import OBS_DIM, OBS_FEATURES, NoiseTuner, TunerConfig, tuned_base_spec

TUNING_ENV_ID: Final[str] = "KalPoseTuning-v0"
TUNING_ENTRY_POINT: Final[str] = "agents.rl_tuned.env:make_tuning_env"

if TUNING_ENV_ID not in registry:
    register(id=TUNING_ENV_ID, entry_point=TUNING_ENTRY_POINT)
_register_agents()

__all__ = [
    "ALGOS",
    "MODELS_DIR",
    "OBS_DIM",
    "OBS_FEATURES",
    "TUNING_ENTRY_POINT",
    "TUNING_ENV_ID",
    "KalPoseTuningEnv",
    "NoiseTuner",
    "RLState",
    "RLTunedAgent",
    "RecurrentActor",
    "TunerConfig",
    "load_rl_agent",
    "make_tuning_env",
    "model_stem",
    "tuned_base_spec",
    "zero_agent",
]
