r"""DeepKalPose: forward and backward EDLKFs combined by a Conditional Output Block (COB).

The paper's pipeline on a window ``S`` (N, T, 4) with mask (N, T)::

    x̂^f = EDLKF_f(S)                    forward branch, k = 1 … T
    x̂^b = flip(EDLKF_b(flip(S)))        backward branch: its own network, trained on reversed windows
    x̂   = COB(x̂^f, x̂^b, S)              empirical: keep the branch that starts nearer to the camera
                                        learned:   x̂_k = x̂^f_k ⊕ w_k (x̂^b_k ⊖ x̂^f_k), w = σ(CNN(…))

Agents (``agents.make_agent(name, scenario=..., checkpoint=PATH)``; weights are the shipped ones in
``agents/weights/`` for ``scenario`` unless ``checkpoint`` names a training-run directory or, for
single-branch agents, one checkpoint):

=========================== ===================================================================
``edlkf-forward``           forward EDLKF (window context: the STFEM sees the whole window)
``edlkf-backward``          backward EDLKF; :meth:`EDLKFAgent.estimate` defaults to reversed input
``edlkf-online``            forward EDLKF with causal context (past frames only): the online mode
``edlkf-online-v2``         the same network trained with the improved recipe (``kalpose train
                            --recipe improved --roles online-v2``: first-measurement init, per-axis
                            bounded gain, fresh data, warm-up + cosine lr, MSE loss and selection)
``deepkalpose``             forward + backward + the paper's empirical COB
``deepkalpose-learned-cob`` forward + backward + the learned confidence network
``*-no-stfem``              the ablation without the STFEM (``edlkf-forward-no-stfem``,
                            ``edlkf-backward-no-stfem``, ``deepkalpose-no-stfem``)
``*-rl``                    the supervised branches fine-tuned with torchrl PPO on the
                            KalPose-v0 reward (``train/rl_finetune.py``): ``edlkf-forward-rl``,
                            ``edlkf-backward-rl``, ``deepkalpose-rl`` (empirical COB)
=========================== ===================================================================

Trained agents also expose ``train_seed``, ``train_seeds`` (the shipped seeds, for mean ± std
tables) and ``training_cost()`` (wall time and frames, read from the logs beside the weights).

Each is batched (``estimate_arrays``) and a recurrent SB3-style policy (``predict``) that steps on
KalPose-v0; the two give the same numbers. A bidirectional agent steps the forward episode with
the forward network and the backward episode with the backward one (the branch is the
observation's ``direction``, so on a one-direction env it runs that one branch, without COB);
:class:`kalpose_env.env.BidirectionalEpisodes` runs both episodes of each window: pass
``agent.cob`` to that wrapper so it applies this agent's COB. A one-branch agent refuses episodes
streamed in the other direction, and every factory refuses a checkpoint that is not a network of
its role (direction, STFEM, context: :func:`~agents.deepkalpose.factories.check_role`).

The modules: :mod:`~agents.deepkalpose.cob` (the learned COB network and its checkpoints),
:mod:`~agents.deepkalpose.shipped` (where the shipped weights live, their seeds and training
cost), :mod:`~agents.deepkalpose.agent` (:class:`EDLKFAgent`, :class:`DeepKalPoseAgent`) and
:mod:`~agents.deepkalpose.factories` (the names above, registered on import). The EDLKF network
itself is :mod:`agents.edlkf`.
"""

from agents.deepkalpose.agent import DeepKalPoseAgent, EDLKFAgent, LoggedTraining
from agents.deepkalpose.cob import COB_FEATURES, COB_KIND, CobConfig, LearnedCOB, load_cob, save_cob
from agents.deepkalpose.factories import AGENTS
from agents.deepkalpose.shipped import (
    RECIPE_BATCH,
    RECIPE_WINDOW,
    ROLES,
    WEIGHTS_DIR,
    role_path,
    seed_dir,
    shipped_scenarios,
    shipped_seeds,
    training_cost,
)

__all__ = [
    "AGENTS",
    "COB_FEATURES",
    "COB_KIND",
    "RECIPE_BATCH",
    "RECIPE_WINDOW",
    "ROLES",
    "WEIGHTS_DIR",
    "CobConfig",
    "DeepKalPoseAgent",
    "EDLKFAgent",
    "LearnedCOB",
    "LoggedTraining",
    "load_cob",
    "role_path",
    "save_cob",
    "seed_dir",
    "shipped_scenarios",
    "shipped_seeds",
    "training_cost",
]
