"""The enhanced deep-learning Kalman filter (EDLKF) of DeepKalPose, after KalmanNet.

* :mod:`agents.edlkf.config` — :class:`EDLKFConfig` (architecture and behaviour switches) and
  :class:`Normalisation` (input statistics), both stored in every checkpoint.
* :mod:`agents.edlkf.ops` — tensor functions: ``wrap``, ``pose_diff`` (⊖), ``encode_pose``,
  ``paper_loss``, ``init_uniform``, ``n_parameters``.
* :mod:`agents.edlkf.modules` — the gain's :class:`SplitGRUCell` and the :class:`STFEM`.
* :mod:`agents.edlkf.network` — :class:`EDLKF`: the predict → gain → update loop (its docstring
  gives the equations), its recurrent :class:`Carry`, and ``run_batched`` (numpy inference).
* :mod:`agents.edlkf.checkpoints` — ``save_edlkf`` / ``load_edlkf``.

The agents built from EDLKFs (``edlkf-forward``, ``deepkalpose``, …) are in :mod:`agents.deepkalpose`;
the torchrl module that steps an EDLKF in a tensordict is :mod:`agents.torchrl_policy`.
"""

from agents.edlkf.checkpoints import EDLKF_KIND, load_edlkf, save_edlkf
from agents.edlkf.config import (
    CONTEXTS,
    FEAT_DIM,
    FEAT_SOFTCLIP,
    GAINS,
    INITS,
    MISSED,
    WINDOW_CHANNELS,
    Context,
    EDLKFConfig,
    Gain,
    Init,
    Missed,
    Normalisation,
)
from agents.edlkf.modules import STFEM, SplitGRUCell
from agents.edlkf.network import EDLKF, Carry, Prepared, run_batched
from agents.edlkf.ops import TWO_PI, encode_pose, init_uniform, n_parameters, paper_loss, pose_diff, wrap

__all__ = [
    "CONTEXTS",
    "EDLKF",
    "EDLKF_KIND",
    "FEAT_DIM",
    "FEAT_SOFTCLIP",
    "GAINS",
    "INITS",
    "MISSED",
    "STFEM",
    "TWO_PI",
    "WINDOW_CHANNELS",
    "Carry",
    "Context",
    "EDLKFConfig",
    "Gain",
    "Init",
    "Missed",
    "Normalisation",
    "Prepared",
    "SplitGRUCell",
    "encode_pose",
    "init_uniform",
    "load_edlkf",
    "n_parameters",
    "paper_loss",
    "pose_diff",
    "run_batched",
    "save_edlkf",
    "wrap",
]
