"""The EDLKF as a torchrl TensorDict recurrent module gives the batched EDLKF's estimates."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytest.importorskip("torchrl")

from torchrl.collectors import Collector
from torchrl.envs import GymEnv, InitTracker, SerialEnv, TransformedEnv

import kalpose_env  # noqa: F401  (registers KalPose-v0)
from agents.edlkf import EDLKF, EDLKFConfig
from agents.torchrl_policy import CARRY_KEYS, EDLKFModule
from kalpose_env.windows import build_windows

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def windows():
    ds = build_windows("synthetic", "mono", split="subval")
    return ds.subset(np.arange(0, ds.n_windows, ds.n_windows // 12)[:12])


def _batched(model: EDLKF, ds) -> np.ndarray:
    meas = torch.tensor(np.where(ds.detected[..., None], ds.meas, 0.0), dtype=torch.float32)
    with torch.no_grad():
        return model(meas, torch.tensor(ds.detected)).numpy()


@pytest.mark.parametrize("context", ["window", "causal"])
def test_collector_rollout_equals_batched_edlkf(windows, context):
    torch.manual_seed(0)
    model = EDLKF(EDLKFConfig(context=context))
    n, t = windows.n_windows, windows.window
    env = TransformedEnv(GymEnv("KalPose-v0", dataset=windows, context=context), InitTracker())
    module = EDLKFModule(model)
    env.append_transform(module.make_tensordict_primer())
    collector = Collector(env, module, frames_per_batch=n * t, total_frames=n * t)
    data = next(iter(collector))
    collector.shutdown()
    assert set(CARRY_KEYS) <= set(data.keys())
    assert data["is_init"].reshape(n, t)[:, 0].all() and not data["is_init"].reshape(n, t)[:, 1:].any()
    act = data["action"].reshape(n, t, 4).numpy()
    np.testing.assert_allclose(act, _batched(model, windows), rtol=1e-5, atol=1e-4)


def test_vectorised_rollout_equals_batched_edlkf(windows):
    """Two envs in a SerialEnv (batch shape [2]) with env.rollout: each env sees its own windows."""
    torch.manual_seed(1)
    model = EDLKF(EDLKFConfig())
    halves = [windows.subset(np.arange(0, 6)), windows.subset(np.arange(6, 12))]
    env = TransformedEnv(
        SerialEnv(2, [lambda h=h: GymEnv("KalPose-v0", dataset=h) for h in halves]), InitTracker()
    )
    module = EDLKFModule(model)
    env.append_transform(module.make_tensordict_primer())
    td = env.rollout(6 * windows.window, module, break_when_any_done=False)
    env.close()
    for i, h in enumerate(halves):
        act = td["action"][i].reshape(6, windows.window, 4).numpy()
        np.testing.assert_allclose(act, _batched(model, h), rtol=1e-5, atol=1e-4)


def test_missing_is_init_raises_instead_of_resetting_every_step(windows):
    """Without InitTracker the module used to reset at every step (actions off by up to 1.44 m)."""
    model = EDLKF(EDLKFConfig())
    module = EDLKFModule(model)
    plain = TransformedEnv(GymEnv("KalPose-v0", dataset=windows), module.make_tensordict_primer())
    td = plain.reset()
    assert "is_init" not in td.keys()
    with pytest.raises(KeyError, match="InitTracker"):
        module(td)
    tracked = TransformedEnv(GymEnv("KalPose-v0", dataset=windows), InitTracker())
    tracked.append_transform(module.make_tensordict_primer())
    td = module(tracked.reset())
    assert td["action"].shape == (4,)
