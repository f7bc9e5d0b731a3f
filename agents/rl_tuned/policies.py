"""Noise policies behind the RL-tuned agents, and their model files (shipped or trained).

A :class:`NoisePolicy` maps tuning observations (N, OBS_DIM) to actions (N, A) for N tracks at
once, carrying a recurrent state between frames. Three kinds, one per training algorithm:

* :class:`SB3Policy` — a stable-baselines3 ``PPO`` (``MlpPolicy``) or sb3-contrib ``RecurrentPPO``
  (``MlpLstmPolicy``) model, loaded from SB3's zip with :func:`load_sb3` (SB3's own loader; the
  learning-rate and clip schedules are replaced by constants so that no pickled callable is read).
* :class:`TorchPolicy` — the torchrl-trained recurrent actor :class:`RecurrentActor`, plain torch
  (no torchrl needed at inference), loaded from ``safetensors`` weights + a JSON config: loading
  never unpickles anything.
* :class:`ZeroPolicy` — always 0: the base filter (``kf-cv-tuned``) exactly.

Every model file has a JSON sidecar ``<stem>.json`` with the tuner config, the base filter spec it
was trained on and the training summary, so the agent rebuilds exactly the filter the policy saw.
Both are one artefact of :mod:`kalpose_env.store` (kind ``rl-tuner``): written atomically, the
model file and the sidecar hashed, a flipped byte or a truncated zip refused before SB3 or
safetensors parse anything.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Protocol

import numpy as np
import numpy.typing as npt
import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import Tensor, nn

from agents.rl_tuned.tuner import OBS_CLIP, OBS_DIM, TunerConfig
from kalpose_env import store
from kalpose_env.serial import config_from_dict, config_to_dict

#: Directory of the shipped trained models: ``<algo>-<scenario>.{zip,safetensors}`` + ``.json``.
MODELS_DIR: Final[Path] = Path(__file__).resolve().parent.parent / "rl_models"
#: Algorithm names (CLI ``--algo``) → agent names.
ALGOS: Final[dict[str, str]] = {
    "ppo": "rl-ppo",
    "recurrent-ppo": "rl-recurrent-ppo",
    "torchrl-ppo": "rl-torchrl-ppo",
}
RNN_KINDS: Final[tuple[str, ...]] = ("gru", "lstm")
ObsBatch = npt.NDArray[np.float32]
ActBatch = npt.NDArray[np.float32]


class NoisePolicy(Protocol):
    """``act(obs (N, D), state, episode_start (N,)) -> (actions (N, A), state)``, deterministic."""

    def act(
        self, obs: ObsBatch, state: Any, episode_start: npt.NDArray[np.bool_]
    ) -> tuple[ActBatch, Any]: ...


class ZeroPolicy:
    """The all-zero action: the tuner's base filter unchanged."""

    def __init__(self, action_dim: int) -> None:
        self.action_dim = action_dim

    def act(self, obs: ObsBatch, state: Any, episode_start: npt.NDArray[np.bool_]) -> tuple[ActBatch, Any]:
        return np.zeros((len(obs), self.action_dim), np.float32), state


class SB3Policy:
    """An SB3 model's deterministic ``predict`` (its LSTM state handled by SB3 itself)."""

    def __init__(self, model: Any) -> None:
        self.model = model

    def act(self, obs: ObsBatch, state: Any, episode_start: npt.NDArray[np.bool_]) -> tuple[ActBatch, Any]:
        action, new_state = self.model.predict(
            np.asarray(obs, np.float32), state=state, episode_start=episode_start, deterministic=True
        )
        return np.asarray(action, np.float32).reshape(len(obs), -1), new_state


# --------------------------------------------------------------------------------------------
# the torchrl-trained recurrent actor (plain torch)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ActorConfig:
    """Shape of :class:`RecurrentActor`: ``rnn`` "gru" or "lstm", widths, in/out sizes."""

    obs_dim: int = OBS_DIM
    action_dim: int = 4
    hidden: int = 32
    rnn: str = "gru"

    def __post_init__(self) -> None:
        if self.rnn not in RNN_KINDS:
            raise ValueError(f"unknown rnn {self.rnn!r}; valid: {', '.join(RNN_KINDS)}")

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "RL actor config") -> ActorConfig:
        return config_from_dict(cls, d, source)


class RecurrentActor(nn.Module):
    """obs → ``embed`` (Linear + tanh) → ``rnn`` (GRU/LSTM, batch first) → ``head`` → [loc, scale].

    The head outputs ``2 A`` numbers: the location of a TanhNormal over [-1, 1]^A and its raw
    scale. The deterministic action is ``tanh(loc)`` (torchrl's TanhNormal deterministic sample).
    The three parts are separate attributes so that torchrl can wrap them as TensorDict modules
    (``train/rl_torchrl.py``) while inference here needs only torch.
    """

    def __init__(self, config: ActorConfig) -> None:
        super().__init__()
        self.config = config
        h = config.hidden
        self.embed = nn.Sequential(nn.Linear(config.obs_dim, h), nn.Tanh())
        rnn_cls = nn.GRU if config.rnn == "gru" else nn.LSTM
        self.rnn = rnn_cls(h, h, batch_first=True)
        self.head = nn.Sequential(nn.Linear(h, h), nn.Tanh(), nn.Linear(h, 2 * config.action_dim))

    def initial_state(self, n: int) -> tuple[Tensor, ...]:
        """Zero recurrent state for n tracks: ``(h,)`` for a GRU, ``(h, c)`` for an LSTM, (1, n, H)."""
        z = torch.zeros(1, n, self.config.hidden)
        return (z,) if self.config.rnn == "gru" else (z, z.clone())

    def forward(self, obs: Tensor, state: tuple[Tensor, ...]) -> tuple[Tensor, tuple[Tensor, ...]]:
        """One step: obs (n, D) → deterministic action (n, A) and the next state."""
        e = self.embed(obs)[:, None, :]
        if self.config.rnn == "gru":
            out, h = self.rnn(e, state[0])
            new: tuple[Tensor, ...] = (h,)
        else:
            out, (h, c) = self.rnn(e, (state[0], state[1]))
            new = (h, c)
        loc = self.head(out[:, 0])[:, : self.config.action_dim]
        return torch.tanh(loc), new


class TorchPolicy:
    """:class:`RecurrentActor` as a :class:`NoisePolicy` (state: a tuple of (1, N, H) tensors)."""

    def __init__(self, actor: RecurrentActor) -> None:
        self.actor = actor.eval()

    def act(self, obs: ObsBatch, state: Any, episode_start: npt.NDArray[np.bool_]) -> tuple[ActBatch, Any]:
        n = len(obs)
        with torch.no_grad():
            if state is None or state[0].shape[1] != n:
                state = self.actor.initial_state(n)
            start = torch.as_tensor(np.asarray(episode_start, dtype=bool).reshape(n))
            if bool(start.any()):
                keep = (~start).to(torch.float32)[None, :, None]
                state = tuple(s * keep for s in state)
            action, new = self.actor(torch.as_tensor(np.asarray(obs, np.float32)), state)
        return action.numpy().astype(np.float32), new


# --------------------------------------------------------------------------------------------
# model files
# --------------------------------------------------------------------------------------------


def model_stem(algo: str, scenario: str, directory: str | Path = MODELS_DIR, reward: str = "paper") -> Path:
    """``DIR/<algo>-<scenario>`` for the paper reward, ``DIR/<algo>-<scenario>-<reward>`` for a
    policy trained on another reward (``iou3d``, ``acc``); add ``.zip`` / ``.safetensors`` / ``.json``."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algo {algo!r}; valid: {', '.join(ALGOS)}")
    from kalpose_env.metrics import check_reward

    check_reward(reward)
    return Path(directory) / (f"{algo}-{scenario}" if reward == "paper" else f"{algo}-{scenario}-{reward}")


def agent_name(algo: str, reward: str = "paper") -> str:
    """The agent name of a tuner: ``rl-ppo`` (paper reward), ``rl-ppo-iou3d``, ``rl-ppo-acc``, ..."""
    return ALGOS[algo] if reward == "paper" else f"{ALGOS[algo]}-{reward}"


#: Artefact kind of a trained RL tuner in :mod:`kalpose_env.store`.
RL_KIND: Final[str] = "rl-tuner"


def payload_suffix(algo: str) -> str:
    """The model file of ``algo``: SB3's ``.zip`` or the torchrl actor's ``.safetensors``."""
    return ".safetensors" if algo == "torchrl-ppo" else ".zip"


def save_rl_model(stem: Path, meta: dict[str, Any], data: bytes) -> Path:
    """Store a trained model: ``<stem>.zip`` / ``.safetensors`` (``data``) then ``<stem>.json``
    (``meta``: algo, tuner config, base spec, training summary), atomically, everything hashed."""
    return store.write_artifact(stem, RL_KIND, meta, {payload_suffix(str(meta["algo"])): data})


def read_model(stem: Path) -> store.Artifact:
    """The verified stored model at ``stem`` (sidecar and model file checked against their hashes)."""
    path = store.sidecar_path(stem)
    if not path.exists():
        raise FileNotFoundError(f"no RL-tuned model at {path} (train one: kalpose tune-rl ...)")
    return store.read_artifact(path, kind=RL_KIND)


def read_meta(stem: Path) -> dict[str, Any]:
    """The JSON sidecar of a model (tuner config, base spec, training summary), verified."""
    return read_model(stem).meta


def load_sb3(algo: str, path: str | Path | bytes, action_dim: int | None = None) -> Any:
    """Load an SB3 zip for ``algo`` "ppo" or "recurrent-ppo" on CPU (SB3's own loader).

    The entries SB3 stores as pickled objects that inference does not need or that are known
    here — the learning-rate and clip schedules and (given ``action_dim``) the observation and
    action spaces — are passed as ``custom_objects``, so SB3 does not unpickle them.
    """
    from gymnasium import spaces

    const: dict[str, Any] = {"learning_rate": 0.0, "lr_schedule": _zero, "clip_range": _zero}
    if action_dim is not None:
        const["observation_space"] = spaces.Box(-OBS_CLIP, OBS_CLIP, (OBS_DIM,), np.float32)
        const["action_space"] = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
    source: Any = io.BytesIO(path) if isinstance(path, bytes) else str(path)
    if algo == "ppo":
        from stable_baselines3 import PPO

        return PPO.load(source, device="cpu", custom_objects=const)
    if algo == "recurrent-ppo":
        from sb3_contrib import RecurrentPPO

        return RecurrentPPO.load(source, device="cpu", custom_objects=const)
    raise ValueError(f"{algo!r} is not an SB3 algorithm")


def _zero(_: float) -> float:
    return 0.0


def actor_bytes(actor: RecurrentActor) -> bytes:
    """The actor's weights as safetensors bytes (store them with :func:`save_rl_model`)."""
    tensors = {k: v.detach().cpu().contiguous() for k, v in actor.state_dict().items()}
    return bytes(st_save(tensors))


def actor_from_bytes(data: bytes, config: ActorConfig, source: str = "actor") -> RecurrentActor:
    """A :class:`RecurrentActor` with the weights in ``data`` (no pickle)."""
    actor = RecurrentActor(config)
    try:
        actor.load_state_dict(st_load(data))
    except (SafetensorError, RuntimeError) as exc:
        raise store.ArtifactError(f"{source}: weights do not fit the actor config: {exc}") from exc
    return actor.eval()


def load_policy(algo: str, art: store.Artifact) -> NoisePolicy:
    """The :class:`NoisePolicy` of the verified stored model ``art``."""
    meta = art.meta
    data = art.payload(payload_suffix(algo))
    if algo == "torchrl-ppo":
        cfg = ActorConfig.from_dict(meta["actor"], f"{art.path}: actor")
        return TorchPolicy(actor_from_bytes(data, cfg, str(art.payload_path(".safetensors"))))
    action_dim = TunerConfig.from_dict(meta["tuner"], f"{art.path}: tuner").action_dim
    try:
        model = load_sb3(algo, data, action_dim)
    except Exception as exc:  # SB3 raises assorted errors on a zip that is not its own
        raise store.ArtifactError(f"{art.payload_path('.zip')}: not a loadable SB3 model: {exc}") from exc
    return SB3Policy(model)


def save_torch_actor(actor: RecurrentActor, stem: Path) -> Path:
    """Write the actor's weights to ``<stem>.safetensors`` atomically (the sidecar, written last by
    :func:`save_rl_model`, records their hash); returns the path."""
    from kalpose_env.atomic import atomic_write_bytes

    return atomic_write_bytes(stem.with_suffix(".safetensors"), actor_bytes(actor))


def load_torch_actor(stem: Path, config: ActorConfig) -> RecurrentActor:
    """The :class:`RecurrentActor` stored at ``stem``, verified against its sidecar (no pickle)."""
    art = read_model(stem)
    return actor_from_bytes(art.payload(".safetensors"), config, str(art.payload_path(".safetensors")))
