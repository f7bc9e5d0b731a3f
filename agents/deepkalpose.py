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
the forward network and the backward episode with the backward one (episodes alternate, as
:class:`kalpose_env.env.BidirectionalEpisodes` runs them); pass ``agent.cob`` to that wrapper so it
applies this agent's COB.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from agents.base import Agent, BoolArray, Direction, FloatArray, ObsDict, batch_observation, register_agent
from agents.checkpoint import CheckpointError, exists, load_state_into, load_tensors, save_tensors
from agents.edlkf import (
    EDLKF,
    Carry,
    Normalisation,
    check_inputs,
    init_uniform,
    load_edlkf,
    run_batched,
    wrap,
)
from kalpose_env.cob import CobFn, empirical_cob, end_depths

WEIGHTS_DIR: Final[Path] = Path(__file__).resolve().parent / "weights"
COB_KIND: Final[str] = "learned-cob"
#: Roles of the networks a scenario's weight set can hold.
ROLES: Final[tuple[str, ...]] = (
    "forward",
    "backward",
    "online",
    "forward-no-stfem",
    "backward-no-stfem",
    "cob",
)
COB_FEATURES: Final[int] = 22


# ============================================================================ learned COB
@dataclass(frozen=True)
class CobConfig:
    """The learned COB network."""

    channels: int = 16
    """Width of its two conv layers."""
    per: str = "frame"
    """``frame`` (a weight per frame) or ``window`` (one weight per window, mean of the logits)."""

    def __post_init__(self) -> None:
        if self.per not in ("frame", "window"):
            raise ValueError(f"unknown COB granularity {self.per!r}; valid: frame, window")


class LearnedCOB(nn.Module):
    r"""A confidence network that weights the two branches, trained with the branches frozen.

    Per frame k, features (B, T, 22) from the two branches and the measurements, in the forward
    branch's normalised coordinates: x̂^f, x̂^b (x, y, z), x̂^b ⊖ x̂^f (x, y, z, sin, cos - 1),
    (x̂^f - r) and (x̂^b - r) on detected frames, the mask, k / (T - 1), the measured depth at the
    two window ends and the empirical COB's choice. Two kernel-3 convs (non-causal: the COB is
    offline) give a logit per frame; ``w = σ(logit)`` is the weight of the backward branch::

        x̂_k = x̂^f_k + w_k (x̂^b_k - x̂^f_k)            for x, y, z
        θ̂_k = θ^f_k + w_k wrap(θ^b_k - θ^f_k)         (interpolation along the short arc)

    With ``per="window"`` the logits are averaged over the window first (one weight per window).
    """

    norm_mean: Tensor
    norm_std: Tensor

    def __init__(self, config: CobConfig | None = None, norm: Normalisation | None = None) -> None:
        super().__init__()
        self.config = cfg = config or CobConfig()
        self.norm = norm or Normalisation()
        self.register_buffer("norm_mean", torch.tensor(self.norm.mean, dtype=torch.float32))
        self.register_buffer("norm_std", torch.tensor(self.norm.std, dtype=torch.float32))
        self.conv1 = nn.Conv1d(COB_FEATURES, cfg.channels, 3, padding=1)
        self.conv2 = nn.Conv1d(cfg.channels, cfg.channels, 3, padding=1)
        self.head = nn.Conv1d(cfg.channels, 1, 1)
        init_uniform(self, torch.Generator().manual_seed(0))

    def reset_parameters(self, generator: torch.Generator) -> None:
        init_uniform(self, generator)

    def features(self, fwd: Tensor, bwd: Tensor, meas: Tensor, det: Tensor) -> Tensor:
        """The (B, T, 22) input described in the class docstring (inputs physical)."""
        b, t, _ = fwd.shape
        m = det.to(fwd.dtype).unsqueeze(-1)
        fn = (fwd[..., :3] - self.norm_mean) / self.norm_std
        bn = (bwd[..., :3] - self.norm_mean) / self.norm_std
        rn = (meas[..., :3] - self.norm_mean) / self.norm_std
        dyaw = wrap(bwd[..., 3:] - fwd[..., 3:])
        z_first, z_last = (torch.as_tensor(a, dtype=fwd.dtype) for a in end_depths(meas.numpy(), det.numpy()))
        zf = torch.where(torch.isfinite(z_first), z_first, torch.zeros_like(z_first))
        zl = torch.where(torch.isfinite(z_last), z_last, torch.zeros_like(z_last))
        zs = torch.stack([zf, zl], dim=-1).sub(self.norm_mean[2]).div(self.norm_std[2])
        emp = (z_last < z_first).to(fwd.dtype)
        pos = torch.linspace(0.0, 1.0, t, dtype=fwd.dtype).view(1, t, 1).expand(b, t, 1)
        return torch.cat(
            [
                fn,
                bn,
                bn - fn,
                torch.sin(dyaw),
                torch.cos(dyaw) - 1.0,
                (fn - rn) * m,
                (bn - rn) * m,
                m,
                pos,
                zs.unsqueeze(1).expand(b, t, 2),
                emp.view(b, 1, 1).expand(b, t, 1),
            ],
            dim=-1,
        )

    def weights(self, fwd: Tensor, bwd: Tensor, meas: Tensor, det: Tensor) -> Tensor:
        """Backward-branch weights w (B, T) in [0, 1]."""
        h = self.features(fwd, bwd, meas, det).transpose(1, 2)
        h = F.relu(self.conv1(h))
        h = F.relu(self.conv2(h))
        logit = self.head(h)[:, 0]
        if self.config.per == "window":
            logit = logit.mean(dim=1, keepdim=True).expand_as(logit)
        return torch.sigmoid(logit)

    def forward(self, fwd: Tensor, bwd: Tensor, meas: Tensor, det: Tensor) -> tuple[Tensor, Tensor]:
        """``(combined (B, T, 4), w (B, T))`` for physical branch outputs and measurements."""
        w = self.weights(fwd, bwd, meas, det)
        wu = w.unsqueeze(-1)
        xyz = fwd[..., :3] + wu * (bwd[..., :3] - fwd[..., :3])
        yaw = wrap(fwd[..., 3:] + wu * wrap(bwd[..., 3:] - fwd[..., 3:]))
        return torch.cat([xyz, yaw], dim=-1), w

    def as_cob(self) -> CobFn:
        """This network as a numpy :data:`~kalpose_env.cob.CobFn` (``choice`` = mean weight)."""

        @torch.no_grad()
        def cob(
            forward: FloatArray, backward: FloatArray, meas: FloatArray, detected: BoolArray
        ) -> tuple[FloatArray, FloatArray]:
            m, det = check_inputs(meas, detected)
            f = torch.as_tensor(np.asarray(forward), dtype=torch.float32)
            b = torch.as_tensor(np.asarray(backward), dtype=torch.float32)
            comb, w = self(f, b, torch.as_tensor(m, dtype=torch.float32), torch.as_tensor(det))
            return comb.double().numpy(), w.double().mean(dim=1).numpy()

        return cob


def save_cob(path: str | Path, model: LearnedCOB, **meta: Any) -> Path:
    """Write a learned COB checkpoint."""
    return save_tensors(
        path,
        dict(model.state_dict()),
        COB_KIND,
        {"config": asdict(model.config), "normalisation": model.norm.to_dict(), **meta},
    )


def load_cob(path: str | Path) -> tuple[LearnedCOB, dict[str, Any]]:
    """Read a learned COB checkpoint (eval mode)."""
    tensors, meta = load_tensors(path, kind=COB_KIND)
    try:
        cfg = CobConfig(**dict(meta["config"]))
        norm = Normalisation.from_dict(dict(meta["normalisation"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad COB config in the JSON: {exc}") from exc
    model = LearnedCOB(cfg, norm)
    load_state_into(model, tensors, str(path))
    model.eval()
    return model, meta


# ============================================================================ agents
State = tuple[npt.NDArray[Any], ...]


def _obs_tensors(observation: ObsDict) -> tuple[Tensor, Tensor, Tensor, bool]:
    window, mask, step, single = batch_observation(observation)
    mask = mask & np.isfinite(window).all(axis=-1)
    window = np.where(mask[..., None], window, 0.0)
    w = torch.as_tensor(window, dtype=torch.float32)
    return w, torch.as_tensor(mask), torch.as_tensor(step), single


def _reset_rows(step: Tensor, episode_start: npt.NDArray[np.bool_] | None) -> Tensor:
    reset = step == 0
    if episode_start is not None:
        reset = reset | torch.as_tensor(np.asarray(episode_start, dtype=bool).reshape(-1))
    return reset


def _carry_from_state(state: Any, b: int) -> Carry | None:
    if state is None:
        return None
    parts = [torch.as_tensor(np.asarray(a)) for a in state]
    if len(parts) != len(Carry._fields) or parts[0].shape[0] != b:
        return None
    return Carry(*parts)


def _state_from_carry(carry: Carry) -> State:
    return tuple(t.detach().numpy().copy() for t in carry)


class _LoggedTraining(Agent):
    """An agent whose networks were trained with logs beside their checkpoints."""

    #: Checkpoint stems of the networks this agent runs (set by the factories).
    cost_paths: Sequence[Path] = ()

    def training_cost(self) -> dict[str, Any] | None:
        return training_cost(self.cost_paths) if self.cost_paths else None


class EDLKFAgent(_LoggedTraining):
    """One EDLKF as an agent: batched over windows and a recurrent one-step policy.

    ``estimate_arrays`` runs the network on the windows *in the order given* (stream order), as
    ``predict`` does on the env's stream. ``branch="backward"`` only changes the default direction
    of :meth:`estimate` (reversed windows, output flipped back), so ``kalpose compare`` scores the
    backward branch the way it is meant to run.
    """

    def __init__(self, model: EDLKF, branch: Direction = "forward", source: str = "") -> None:
        self.model = model.eval()
        self.branch: Direction = branch
        self.source = source

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        return run_batched(self.model, meas, detected)

    def estimate(self, ds: Any, direction: Direction | None = None) -> FloatArray:
        return super().estimate(ds, direction or self.branch)

    @torch.no_grad()
    def trace_arrays(self, meas: FloatArray, detected: BoolArray) -> dict[str, npt.NDArray[Any]]:
        """Base trace plus the EDLKF's ``prior`` (FSP output), ``innovation`` and gain ``K``."""
        m, det = check_inputs(meas, detected)
        tr = self.model.forward_trace(torch.as_tensor(m, dtype=torch.float32), torch.as_tensor(det))
        out: dict[str, npt.NDArray[Any]] = {
            "measurement": m,
            "detected": det,
            **{k: v.double().numpy() for k, v in tr.items()},
        }
        return out

    @torch.no_grad()
    def predict(
        self,
        observation: ObsDict,
        state: Any = None,
        episode_start: npt.NDArray[np.bool_] | None = None,
        deterministic: bool = False,
    ) -> tuple[npt.NDArray[np.float32], Any]:
        """One EDLKF step per env; ``state`` is the :class:`~agents.edlkf.Carry` as numpy arrays."""
        w, m, k, single = _obs_tensors(observation)
        carry = _carry_from_state(state, w.shape[0])
        x, carry = self.model.step_window(carry, w, m, k, _reset_rows(k, episode_start))
        out = x.numpy().astype(np.float32)
        return (out[0] if single else out), _state_from_carry(carry)


class DeepKalPoseAgent(_LoggedTraining):
    """Forward + backward EDLKF and a COB (``"empirical"`` or a :class:`LearnedCOB`).

    ``estimate_arrays(meas, detected)`` (forward time): forward net on the windows, backward net on
    the reversed windows (flipped back), then the COB. ``predict`` steps the episodes of
    :class:`~kalpose_env.env.BidirectionalEpisodes`: the first episode of each env is a forward
    one, and each new episode switches branch (state carries the branch and both carries).
    """

    def __init__(self, forward: EDLKF, backward: EDLKF, cob: LearnedCOB | None = None) -> None:
        self.forward_model = forward.eval()
        self.backward_model = backward.eval()
        self.cob_model = cob.eval() if cob is not None else None
        self.cob: CobFn = cob.as_cob() if cob is not None else empirical_cob

    def debug_branches(self) -> tuple[Agent, Agent, CobFn]:
        """``(forward agent, backward agent, COB)`` for ``kalpose debug``."""
        return EDLKFAgent(self.forward_model), EDLKFAgent(self.backward_model, "backward"), self.cob

    def branches(self, meas: FloatArray, detected: BoolArray) -> tuple[FloatArray, FloatArray]:
        """``(forward, backward)`` estimates (N, T, 4), both in forward time."""
        m, det = check_inputs(meas, detected)
        fwd = run_batched(self.forward_model, m, det)
        bwd = run_batched(self.backward_model, m[:, ::-1], det[:, ::-1])[:, ::-1]
        return fwd, np.ascontiguousarray(bwd)

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        m, det = check_inputs(meas, detected)
        fwd, bwd = self.branches(m, det)
        combined, _ = self.cob(fwd, bwd, m, det)
        return np.asarray(combined, dtype=np.float64)

    @torch.no_grad()
    def predict(
        self,
        observation: ObsDict,
        state: Any = None,
        episode_start: npt.NDArray[np.bool_] | None = None,
        deterministic: bool = False,
    ) -> tuple[npt.NDArray[np.float32], Any]:
        """Step the current branch; state = (branch (B,), forward carry…, backward carry…)."""
        w, m, k, single = _obs_tensors(observation)
        b = w.shape[0]
        reset = _reset_rows(k, episode_start)
        n = len(Carry._fields)
        if state is None or len(state) != 1 + 2 * n or np.asarray(state[0]).shape[0] != b:
            branch = torch.zeros(b, dtype=torch.bool)  # first episode: forward
            fc = bc = None
        else:
            branch = torch.as_tensor(np.asarray(state[0], dtype=bool))
            branch = torch.where(reset, ~branch, branch)
            fc, bc = _carry_from_state(state[1 : 1 + n], b), _carry_from_state(state[1 + n :], b)
        xf, fc = self.forward_model.step_window(fc, w, m, k, reset)
        xb, bc = self.backward_model.step_window(bc, w, m, k, reset)
        x = torch.where(branch.view(-1, 1), xb, xf)
        out = x.numpy().astype(np.float32)
        new_state = (branch.numpy().copy(), *_state_from_carry(fc), *_state_from_carry(bc))
        return (out[0] if single else out), new_state


# ============================================================================ weights and factories
def seed_dir(train_seed: int) -> Path:
    """Shipped weights of training seed 0 live in ``agents/weights/``, seed k in ``weights/seedK/``."""
    return WEIGHTS_DIR if train_seed == 0 else WEIGHTS_DIR / f"seed{train_seed}"


def shipped_seeds(scenario: str | None, roles: Sequence[str]) -> list[int]:
    """Training seeds with shipped weights for every one of ``roles`` of ``scenario``."""
    if scenario is None:
        return []
    seeds = [0, *sorted(int(p.name[4:]) for p in WEIGHTS_DIR.glob("seed*") if p.name[4:].isdigit())]
    return [s for s in seeds if all(exists(seed_dir(s) / f"{scenario}_{r}") for r in roles)]


def role_path(role: str, scenario: str | None, checkpoint: str | Path | None, train_seed: int = 0) -> Path:
    """Where the checkpoint of ``role`` lives.

    ``checkpoint`` may be a training-run directory (``DIR/ROLE.json`` or ``DIR/SCENARIO_ROLE.json``)
    or, for a single network, that checkpoint itself; otherwise the shipped
    ``agents/weights/SCENARIO_ROLE.json`` (training seed 0) or ``agents/weights/seedK/...``.
    """
    if checkpoint is not None:
        c = Path(checkpoint)
        if c.is_dir():
            for cand in (c / role, c / f"{scenario}_{role}"):
                if exists(cand):
                    return cand
            raise CheckpointError(f"no checkpoint for {role!r} in {c} (expected {role}.json/.safetensors)")
        return c
    if scenario is None:
        raise CheckpointError(
            "EDLKF agents need scenario=... (shipped weights) or checkpoint=PATH (a training run)"
        )
    p = seed_dir(train_seed) / f"{scenario}_{role}"
    if not exists(p):
        raise CheckpointError(
            f"no shipped {role!r} weights for scenario {scenario!r}, training seed {train_seed} "
            f"({p}.json); make them with "
            f"`kalpose train --scenario {scenario} --roles {role} --ship` or pass checkpoint=RUN_DIR"
        )
    return p


def _load(role: str, scenario: str | None, checkpoint: str | Path | None, train_seed: int = 0) -> EDLKF:
    model, _ = load_edlkf(role_path(role, scenario, checkpoint, train_seed))
    return model


#: Batch size and window length of the paper recipe, which the shipped weights were trained with
#: (checkpoints written since record their own under ``meta["training"]``).
RECIPE_BATCH: Final[int] = 128
RECIPE_WINDOW: Final[int] = 20


def training_cost(paths: Sequence[Path]) -> dict[str, Any]:
    """Training wall time, supervised frames and RL environment steps of the networks of
    ``paths`` (checkpoint stems).

    Read from each checkpoint's ``.log.csv`` beside it (``SCENARIO_ROLE.log.csv`` shipped,
    ``ROLE.log.csv`` in a run directory): its last row's ``iteration`` and ``seconds``.
    ``frames`` = iterations × batch × T (every iteration runs a batch of T-frame windows);
    ``env_steps`` = the environment steps of RL fine-tuning (whose supervised start is included
    as a part of its own). Sums over the networks; ``wall_s`` is None when a log lacks
    ``seconds``; ``parts`` gives each network's own figures.
    """
    import csv

    parts: dict[str, dict[str, Any]] = {}
    for p in paths:
        log = p.parent / f"{p.name}.log.csv"
        if not log.is_file():
            parts[p.name] = {"iterations": None, "frames": None, "env_steps": 0, "wall_s": None}
            continue
        with log.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        last = rows[-1] if rows else {}
        _, meta = load_tensors(p)
        train = meta.get("training", {}) if isinstance(meta.get("training"), dict) else {}
        its = int(float(last.get("iteration") or 0))
        secs = last.get("seconds")
        wall = float(secs) if secs else None
        if train.get("kind") == "rl-finetune":
            # RL fine-tuning logs environment steps in the iteration column; the supervised
            # network it started from is part of its cost.
            src = seed_dir(int(train.get("from_seed", 0))) / str(train["from"])
            base = training_cost([src])
            parts.update(base["parts"])
            parts[p.name] = {"iterations": None, "frames": 0, "env_steps": its, "wall_s": wall}
            continue
        frames = its * int(train.get("batch_size", RECIPE_BATCH)) * int(train.get("window", RECIPE_WINDOW))
        parts[p.name] = {"iterations": its, "frames": frames, "env_steps": 0, "wall_s": wall}

    def total(key: str) -> Any:
        vals = [v[key] for v in parts.values()]
        return None if any(x is None for x in vals) else sum(vals)

    wall_total = total("wall_s")
    return {
        "wall_s": None if wall_total is None else float(wall_total),
        "frames": total("frames"),
        "env_steps": total("env_steps"),
        "parts": parts,
    }


def _with_seeds(
    agent: _LoggedTraining, scenario: str | None, checkpoint: Any, roles: Sequence[str], seed: int
) -> Agent:
    """Record which training seed this is, which seeds are shipped (for mean ± std tables) and
    which checkpoints' logs tell what training cost (:func:`training_cost`)."""
    agent.train_seed = seed
    agent.train_seeds = [] if checkpoint is not None else shipped_seeds(scenario, roles)
    agent.cost_paths = [role_path(r, scenario, checkpoint, seed) for r in roles]
    return agent


def _single(role: str, branch: Direction) -> Any:
    def factory(
        scenario: str | None = None, checkpoint: str | Path | None = None, train_seed: int = 0, **_: Any
    ) -> Agent:  # train=, model=, seed= are accepted and unused: the weights are trained offline
        path = role_path(role, scenario, checkpoint, train_seed)
        model, _meta = load_edlkf(path)
        return _with_seeds(
            EDLKFAgent(model, branch, source=str(path)), scenario, checkpoint, [role], train_seed
        )

    return factory


def _pair(suffix: str, learned: bool) -> Any:
    def factory(
        scenario: str | None = None, checkpoint: str | Path | None = None, train_seed: int = 0, **_: Any
    ) -> Agent:
        roles = ["forward" + suffix, "backward" + suffix] + (["cob" + suffix] if learned else [])
        fwd = _load(roles[0], scenario, checkpoint, train_seed)
        bwd = _load(roles[1], scenario, checkpoint, train_seed)
        cob = load_cob(role_path(roles[2], scenario, checkpoint, train_seed))[0] if learned else None
        return _with_seeds(DeepKalPoseAgent(fwd, bwd, cob), scenario, checkpoint, roles, train_seed)

    return factory


AGENTS: Final[dict[str, Any]] = {
    "edlkf-forward": _single("forward", "forward"),
    "edlkf-backward": _single("backward", "backward"),
    "edlkf-online": _single("online", "forward"),
    "edlkf-forward-no-stfem": _single("forward-no-stfem", "forward"),
    "edlkf-backward-no-stfem": _single("backward-no-stfem", "backward"),
    "deepkalpose": _pair("", learned=False),
    "deepkalpose-learned-cob": _pair("", learned=True),
    "deepkalpose-no-stfem": _pair("-no-stfem", learned=False),
    # supervised weights fine-tuned with torchrl PPO (train/rl_finetune.py), empirical COB
    "edlkf-forward-rl": _single("forward-rl", "forward"),
    "edlkf-backward-rl": _single("backward-rl", "backward"),
    "deepkalpose-rl": _pair("-rl", learned=False),
}
for _name, _factory in AGENTS.items():
    register_agent(_name, _factory)


def shipped_scenarios() -> list[str]:
    """Scenarios with shipped forward weights."""
    return sorted(p.name.removesuffix("_forward.json") for p in WEIGHTS_DIR.glob("*_forward.json"))
