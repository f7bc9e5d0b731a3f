"""The EDLKF as a torchrl TensorDict recurrent module that rolls out on ``GymEnv("KalPose-v0")``.

:class:`EDLKFModule` reads a KalPose-v0 observation from a tensordict, runs one
:meth:`agents.edlkf.EDLKF.step_window` and writes the estimate as the ``action``. Its recurrent
state (the EDLKF :class:`~agents.edlkf.Carry`: previous estimate, the forward features F3/F4 and
the two gain-GRU states) lives *in the tensordict* under the keys of :data:`CARRY_KEYS`: read at
the root, written under ``"next"``, so torchrl's ``step_mdp`` hands it to the next step — the
same contract as torchrl's ``GRUModule``. Episode starts are marked by ``is_init`` (the
``InitTracker`` transform); there the carry restarts from x̂_0 of the new window. Without
``is_init`` in the tensordict the module cannot tell a new episode from the next step, so it
raises (KeyError naming the transform) rather than guess.
:meth:`EDLKFModule.make_tensordict_primer` declares the carry to the env (zeros at reset), like
``GRUModule.make_tensordict_primer()``.

Typical use (a test checks that the collected actions equal the batched EDLKF)::

    env = TransformedEnv(GymEnv("KalPose-v0", dataset=ds), InitTracker())
    module = EDLKFModule(edlkf)
    env.append_transform(module.make_tensordict_primer())
    collector = Collector(env, module, frames_per_batch=ds.window * n, total_frames=ds.window * n)

Importing this module imports torchrl, which switches multiprocessing to spawn: import it from
code guarded by ``if __name__ == "__main__":``.
"""

from __future__ import annotations

from typing import Any, Final

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer

from agents.edlkf.config import FEAT_DIM
from agents.edlkf.network import EDLKF, Carry
from kalpose_env.geometry import POSE_DIM

# Tensordict keys (KalPose-v0's observation keys, the action, the episode-start marker).
WINDOW_KEY: Final[str] = "window"
MASK_KEY: Final[str] = "window_mask"
STEP_KEY: Final[str] = "step"
IS_INIT_KEY: Final[str] = "is_init"
ACTION_KEY: Final[str] = "action"
#: The carry's fields (in :class:`~agents.edlkf.Carry` order) under these keys.
CARRY_KEYS: Final[tuple[str, ...]] = ("edlkf_x", "edlkf_f34", "edlkf_h_a", "edlkf_h_b")


class EDLKFModule(TensorDictModuleBase):
    """One EDLKF step per call on a tensordict of KalPose-v0 observations (any batch shape).

    in_keys: ``window``, ``window_mask``, ``step``, ``is_init`` and the carry keys;
    out_keys: ``action`` and ``("next", carry key)`` for each carry key.

    Two transforms make it work on an env, as for torchrl's ``GRUModule``:

    * ``InitTracker()`` writes ``is_init`` (True at the first step of each episode): there the
      carry restarts from the new window's x̂_0. Without it the module raises ``KeyError``
      (it cannot tell a new episode from the next step, and guessing would carry the last
      window's state into the next one);
    * ``module.make_tensordict_primer()`` declares the carry keys to the env, so a reset puts a
      zero carry in the tensordict and ``step_mdp`` hands ``("next", key)`` to the next step.

    ::

        from torchrl.collectors import Collector
        from torchrl.envs import GymEnv, InitTracker, TransformedEnv

        import kalpose_env  # registers KalPose-v0
        from agents import make_agent
        from agents.torchrl_policy import EDLKFModule

        edlkf = make_agent("edlkf-forward", scenario="synthetic-mono").model  # the shipped network
        env = TransformedEnv(GymEnv("KalPose-v0", split="subval"), InitTracker())
        module = EDLKFModule(edlkf)
        env.append_transform(module.make_tensordict_primer())
        data = env.rollout(20, module)  # one window: data["action"] (20, 4), the EDLKF's estimates

    The actions equal the batched EDLKF on the same windows (tested, also with a ``Collector``
    and a ``SerialEnv``). Only the observation is read; ``info["gt"]`` never reaches the module.
    """

    def __init__(self, edlkf: EDLKF) -> None:
        super().__init__()
        self.edlkf = edlkf.eval()
        self.in_keys = [WINDOW_KEY, MASK_KEY, STEP_KEY, IS_INIT_KEY, *CARRY_KEYS]
        nexts: list[Any] = [("next", k) for k in CARRY_KEYS]
        self.out_keys = [ACTION_KEY, *nexts]

    def carry_shapes(self) -> tuple[tuple[int, ...], ...]:
        """Per-env shapes of the carry fields: x (4,), f34 (10,), h_a (H,), h_b (H,)."""
        h = self.edlkf.config.hidden
        return ((POSE_DIM,), (2 * FEAT_DIM,), (h,), (h,))

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """A primer that puts a zero carry in the tensordict at every reset."""
        specs = {
            k: Unbounded(shape=s, dtype=torch.float32)
            for k, s in zip(CARRY_KEYS, self.carry_shapes(), strict=True)
        }
        return TensorDictPrimer(Composite(specs), expand_specs=True)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        lead = tensordict.batch_size
        window = tensordict.get(WINDOW_KEY).to(torch.float32)
        t = window.shape[-2]
        window = window.reshape(-1, t, POSE_DIM)
        b = window.shape[0]
        mask = tensordict.get(MASK_KEY).reshape(b, t) > 0.5
        k = tensordict.get(STEP_KEY).reshape(b).round().to(torch.int64).clamp(0, t - 1)
        init = tensordict.get(IS_INIT_KEY, None)
        if init is None:
            raise KeyError(
                f"EDLKFModule needs {IS_INIT_KEY!r} in the tensordict to know where episodes start: "
                "add torchrl's InitTracker transform, e.g. TransformedEnv(env, InitTracker()), "
                "then env.append_transform(module.make_tensordict_primer())"
            )
        reset = init.reshape(b).to(torch.bool)
        shapes = self.carry_shapes()
        fields = []
        for key, shape in zip(CARRY_KEYS, shapes, strict=True):
            v = tensordict.get(key, None)
            fields.append(torch.zeros(b, *shape) if v is None else v.reshape(b, *shape).to(torch.float32))
        est, carry = self.edlkf.step_window(Carry(*fields), window, mask, k, reset)
        tensordict.set(ACTION_KEY, est.reshape(*lead, POSE_DIM))
        for key, value, shape in zip(CARRY_KEYS, carry, shapes, strict=True):
            tensordict.set(("next", key), value.reshape(*lead, *shape))
        return tensordict
