"""RL fine-tuning of a supervised EDLKF branch with torchrl PPO (``kalpose finetune-rl``).

The question it answers: starting from the supervised weights, does policy-gradient training on
the KalPose-v0 reward improve the learned filter? Reads top to bottom:

1. Windows — the scenario's ``subtrain`` windows split by whole track exactly as the supervised
   run of ``--train-seed`` split them (:func:`train.supervised.split_by_track`, same fraction and
   seed): PPO rolls out on the training tracks, model selection reads the held-out tracks. The
   ``subval`` split is never touched.
2. Envs — ``GymEnv("KalPose-v0")`` × ``n_envs`` in a ``SerialEnv`` with ``InitTracker`` (episode
   starts reset the EDLKF carry), ``RewardSum`` and the carry primer of
   :class:`~agents.torchrl_policy.EDLKFModule`.
3. Actor — a Gaussian around the EDLKF estimate::

       a_k ~ N(μ_θ(o_0:k), diag σ²),   μ_θ = EDLKF estimate x̂_k,   σ = exp(log σ) (learned)

   The filter's own recursion carries x̂_k (never the sampled a_k), so an action changes only its
   own reward: the problem is a contextual bandit per frame and the right discount is γ = 0
   (A_k = r_k − V(s_k)). The objective E_ε[−ℓ(μ + σε, gt)] is the supervised loss ℓ smoothed by
   the exploration noise, so RL can at best match a gradient the supervised trainer already had
   exactly; what it adds is that it optimises the reward of the env as streamed.
   In the PPO update the actor replays each collected episode as a whole window
   (:meth:`~agents.edlkf.EDLKF.forward` on the window), which is exact back-propagation through the
   recursion, not a one-step truncation.
4. Critic — an MLP on what the env shows at the frame (normalised measurement, cos/sin yaw,
   detected, step fraction) predicting the frame's reward.
5. ``Collector`` → ``GAE(γ=0)`` → ``ClipPPOLoss`` on whole episodes; every ``eval_every`` frames
   the deterministic policy (μ) is scored on the held-out tracks; the checkpoint kept is the best
   of that curve *including step 0 = the supervised weights*, so the result file says honestly
   whether RL improved anything (``best_env_steps`` 0 means it did not).

Outputs (``--out DIR``): ``ROLE-rl.safetensors/.json`` (an EDLKF checkpoint any EDLKF agent loads),
``ROLE-rl.log.csv`` (the curve), ``ROLE-rl.summary.json``. ``--ship`` copies the checkpoint to
``agents/weights/SCENARIO_ROLE-rl.*`` (agents ``edlkf-forward-rl``, ``edlkf-backward-rl``,
``deepkalpose-rl``).

``import torchrl`` switches multiprocessing to spawn: torchrl is imported inside the functions.
"""

from __future__ import annotations

import argparse
import csv
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final

import torch
from torch import Tensor, nn

from agents.edlkf import EDLKF
from kalpose_env.atomic import atomic_write_csv, atomic_write_json
from kalpose_env.geometry import POSE_DIM
from kalpose_env.windows import WindowsDataset

ROLES: Final[tuple[str, ...]] = ("forward", "backward")
LOC_KEY: Final[str] = "loc"
SCALE_KEY: Final[str] = "scale"
VALUE_KEY: Final[str] = "state_value"
CURVE_FIELDS: Final[tuple[str, ...]] = (
    "env_steps",
    "wall_s",
    "val_loss",
    "best_val",
    "train_episode_return",
    "sigma_x",
    "sigma_y",
    "sigma_z",
    "sigma_yaw",
)


@dataclass
class FinetuneArgs:
    """Arguments of ``kalpose finetune-rl``."""

    scenario: str = "kitti-mono"
    """Scenario whose shipped supervised weights are fine-tuned (and whose subtrain windows are used)."""
    role: str = "forward"
    """Branch: ``forward`` or ``backward`` (the env then streams windows reversed)."""
    train_seed: int = 0
    """Which shipped supervised seed to start from (and whose track split to reuse)."""
    seed: int = 0
    """Seed of the PPO run (critic init, env sampling, exploration noise)."""
    steps: int = 61_440
    """Environment steps (frames) to collect (about the RL noise tuners' budget of 60,416)."""
    n_envs: int = 16
    """Environments in the SerialEnv."""
    episodes_per_env: int = 16
    """Whole episodes per env per collected batch (frames per batch = n_envs · this · T)."""
    minibatch_episodes: int = 128
    """Episodes per PPO minibatch."""
    n_epochs: int = 4
    """PPO epochs per batch."""
    lr: float = 3e-6
    """Adam learning rate of the EDLKF weights (the supervised recipe used 1e-3 from scratch)."""
    std_lr: float = 1e-3
    """Adam learning rate of log σ."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic."""
    init_std: tuple[float, float, float, float] = (0.3, 0.05, 0.6, 0.05)
    """Initial σ of the Gaussian actor: x, y, z in metres, yaw in radians."""
    clip_epsilon: float = 0.2
    """PPO clip ε."""
    val_fraction: float = 0.15
    """Held-out track fraction (must equal the supervised run's to reuse its split)."""
    critic_warmup: int = 2
    """Collected batches in which only the critic learns (the actor waits for a usable baseline:
    with V ≈ 0 the normalised advantages rank windows by difficulty, not actions by quality)."""
    eval_every: int = 10_240
    """Score the deterministic policy on the held-out tracks every this many frames."""
    max_grad_norm: float = 1.0
    """Gradient-norm clipping."""
    out: str = "runs/finetune"
    """Output directory."""
    ship: bool = False
    """Copy the kept checkpoint to ``agents/weights/SCENARIO_ROLE-rl.*``."""
    progress: bool = True
    """Show a progress bar."""
    max_windows: int | None = None
    """Use only this many subtrain windows (tests)."""

    @property
    def out_role(self) -> str:
        return f"{self.role}-rl"


def check_args(args: FinetuneArgs) -> None:
    """Raise ValueError naming the bad argument."""
    if args.role not in ROLES:
        raise ValueError(f"unknown role {args.role!r}; valid: {', '.join(ROLES)}")
    if args.critic_warmup < 0:
        raise ValueError(f"--critic-warmup must be >= 0, got {args.critic_warmup}")
    for name in ("steps", "n_envs", "episodes_per_env", "minibatch_episodes", "n_epochs", "eval_every"):
        if getattr(args, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if len(args.init_std) != POSE_DIM or min(args.init_std) <= 0:
        raise ValueError(f"--init-std needs {POSE_DIM} positive values, got {args.init_std}")


# --------------------------------------------------------------------------------------------
# 1. windows
# --------------------------------------------------------------------------------------------


def split_windows(args: FinetuneArgs) -> tuple[WindowsDataset, WindowsDataset]:
    """``(train, val)``: the supervised run's track split of the scenario's subtrain windows."""
    from train.supervised import TrainArgs, split_by_track, training_windows

    ds = training_windows(TrainArgs(scenario=args.scenario, max_windows=args.max_windows))
    return split_by_track(ds, args.val_fraction, args.train_seed)


def val_loss(model: EDLKF, ds: WindowsDataset, direction: str) -> float:
    """Paper loss of the deterministic EDLKF over ``ds`` streamed in ``direction``."""
    from train.supervised import Batchable, mean_loss

    return mean_loss(model, Batchable.of(ds, direction))


# --------------------------------------------------------------------------------------------
# 3–4. actor and critic
# --------------------------------------------------------------------------------------------


class GaussianEDLKF(nn.Module):
    """μ = the EDLKF estimate, σ = exp(log σ): ``(loc, scale)`` for a step or a whole episode.

    ``step`` mode (collection, tensordict batch ``[n_envs]``): one
    :meth:`~agents.edlkf.EDLKF.step_window` from the carry in the tensordict.
    ``episode`` mode (PPO update, batch ``[episodes, T]`` aligned so that column 0 is each
    episode's first step): :meth:`~agents.edlkf.EDLKF.forward` on the full window shown at the
    last step (the whole window in both contexts), i.e. exact BPTT through the recursion.
    """

    def __init__(self, edlkf: EDLKF, init_std: tuple[float, ...]) -> None:
        super().__init__()
        self.edlkf = edlkf
        self.log_std = nn.Parameter(torch.log(torch.tensor(init_std, dtype=torch.float32)))
        self.episode_mode = False

    def scale(self, like: Tensor) -> Tensor:
        return self.log_std.exp().expand_as(like)


def build_actor(net: GaussianEDLKF, action_spec: Any = None) -> Any:
    """A torchrl ``ProbabilisticActor`` (IndependentNormal) around :class:`GaussianEDLKF`."""
    from tensordict import TensorDictBase
    from tensordict.nn import TensorDictModuleBase
    from torchrl.modules import IndependentNormal, ProbabilisticActor

    from agents.torchrl_policy import CARRY_KEYS, IS_INIT_KEY, MASK_KEY, STEP_KEY, WINDOW_KEY, EDLKFModule

    step_module = EDLKFModule(net.edlkf)

    class LocScale(TensorDictModuleBase):
        def __init__(self) -> None:
            super().__init__()
            self.net = net
            self.in_keys = [WINDOW_KEY, MASK_KEY, STEP_KEY, IS_INIT_KEY, *CARRY_KEYS]
            nexts: list[Any] = [("next", k) for k in CARRY_KEYS]
            self.out_keys = [LOC_KEY, SCALE_KEY, *nexts]

        def forward(self, td: TensorDictBase) -> TensorDictBase:
            if net.episode_mode:
                init = td.get(IS_INIT_KEY).squeeze(-1).to(torch.bool)
                if td.batch_dims != 2 or not bool(init[:, 0].all()) or bool(init[:, 1:].any()):
                    raise ValueError("episode mode needs [episodes, T] batches that start at is_init")
                window = td.get(WINDOW_KEY)[:, -1].to(torch.float32)
                mask = td.get(MASK_KEY)[:, -1] > 0.5
                loc = net.edlkf(window, mask)
            else:
                with torch.no_grad():
                    step_module(td)
                loc = td.get("action").clone()
            td.set(LOC_KEY, loc)
            td.set(SCALE_KEY, net.scale(loc))
            return td

    return ProbabilisticActor(
        LocScale(),
        in_keys=[LOC_KEY, SCALE_KEY],
        out_keys=["action"],
        spec=action_spec,
        distribution_class=IndependentNormal,
        return_log_prob=True,
    )


class CriticNet(nn.Module):
    """V(s_k) from the frame's measurement, detection flag and step fraction (γ = 0: E[r_k])."""

    def __init__(self, edlkf: EDLKF, window: int, hidden: int = 64) -> None:
        super().__init__()
        self.mean: Tensor
        self.std: Tensor
        self.register_buffer("mean", torch.as_tensor(edlkf.norm.mean, dtype=torch.float32).clone())
        self.register_buffer("std", torch.as_tensor(edlkf.norm.std, dtype=torch.float32).clone())
        self.window = window
        self.mlp = nn.Sequential(
            nn.Linear(7, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, 1)
        )

    def forward(self, meas: Tensor, detected: Tensor, step: Tensor) -> Tensor:
        m = meas.to(torch.float32)
        d = detected.to(torch.float32)
        xyz = (m[..., :3] - self.mean) / self.std * d
        yaw = m[..., 3:4]
        feats = [xyz, torch.cos(yaw) * d, torch.sin(yaw) * d, d, step.to(torch.float32) / self.window]
        out: Tensor = self.mlp(torch.cat(feats, dim=-1))
        return out


def build_critic(critic: CriticNet) -> Any:
    from torchrl.modules import ValueOperator

    return ValueOperator(critic, in_keys=["measurement", "detected", "step"], out_keys=[VALUE_KEY])


# --------------------------------------------------------------------------------------------
# 2. envs
# --------------------------------------------------------------------------------------------


def make_env(args: FinetuneArgs, train: WindowsDataset, edlkf: EDLKF) -> Any:
    """``n_envs`` KalPose-v0 envs over the training tracks, with is_init, returns and the carry."""
    from torchrl.envs import Compose, GymEnv, InitTracker, RewardSum, SerialEnv, TransformedEnv

    import kalpose_env  # noqa: F401  (registers KalPose-v0)
    from agents.torchrl_policy import EDLKFModule

    context = edlkf.config.context

    def one() -> Any:
        return GymEnv("KalPose-v0", dataset=train, direction=args.role, context=context, sampling="random")

    env = TransformedEnv(SerialEnv(args.n_envs, one), Compose(InitTracker(), RewardSum()))
    env.append_transform(EDLKFModule(edlkf).make_tensordict_primer())
    env.set_seed(args.seed)
    return env


# --------------------------------------------------------------------------------------------
# 5. training
# --------------------------------------------------------------------------------------------


def _write_curve(path: Path, rows: list[dict[str, float]]) -> None:
    atomic_write_csv(path, CURVE_FIELDS, rows)


def _episodes(data: Any, t: int) -> Any:
    """Collected ``[n_envs, frames]`` → ``[episodes, T]`` rows, each one whole episode."""
    n, f = data.shape
    if f % t:
        raise ValueError(f"frames per env {f} is not a multiple of the episode length {t}")
    eps = data.reshape(n, f // t, t).reshape(-1, t)
    init = eps["is_init"].squeeze(-1)
    if not bool(init[:, 0].all()) or bool(init[:, 1:].any()):
        raise RuntimeError("collected batch is not aligned to episodes (is_init not at column 0 only)")
    return eps


def finetune(args: FinetuneArgs) -> dict[str, Any]:
    """Run the fine-tuning; returns (and writes) the summary."""
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE
    from tqdm import tqdm

    from agents.deepkalpose import role_path
    from agents.edlkf import load_edlkf, save_edlkf
    from train.rl_torchrl import _collector_class

    check_args(args)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    src = role_path(args.role, args.scenario, None, args.train_seed)
    edlkf, src_meta = load_edlkf(src)
    train, val = split_windows(args)
    t = train.window

    net = GaussianEDLKF(edlkf, args.init_std)
    env = make_env(args, train, edlkf)
    actor = build_actor(net, env.action_spec)
    critic_net = CriticNet(edlkf, t)
    critic = build_critic(critic_net)
    frames = args.n_envs * args.episodes_per_env * t
    collector = _collector_class()(
        env, actor, frames_per_batch=frames, total_frames=args.steps, split_trajs=False
    )
    gae = GAE(gamma=0.0, lmbda=1.0, value_network=critic, average_gae=False)
    loss_fn = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=args.clip_epsilon,
        entropy_bonus=False,
        critic_coeff=1.0,
        normalize_advantage=True,
    )
    optim = torch.optim.Adam(
        [
            {"params": list(edlkf.parameters()), "lr": args.lr},
            {"params": [net.log_std], "lr": args.std_lr},
            {"params": list(critic_net.parameters()), "lr": args.critic_lr},
        ]
    )

    def snapshot() -> dict[str, Tensor]:
        return {k: v.detach().clone() for k, v in edlkf.state_dict().items()}

    def sigma_row() -> dict[str, float]:
        s = net.log_std.detach().exp().tolist()
        return {"sigma_x": s[0], "sigma_y": s[1], "sigma_z": s[2], "sigma_yaw": s[3]}

    t0 = time.perf_counter()
    v0 = val_loss(edlkf, val, args.role)
    best: tuple[float, int, dict[str, Tensor]] = (v0, 0, snapshot())
    rows: list[dict[str, float]] = [
        {"env_steps": 0, "wall_s": 0.0, "val_loss": v0, "best_val": v0, **sigma_row()}
    ]
    curve = out / f"{args.out_role}.log.csv"
    _write_curve(curve, rows)
    steps, next_eval = 0, args.eval_every
    bar = tqdm(total=args.steps, disable=not args.progress, desc=f"finetune-rl {args.role}", unit="frame")
    for n_batch, data in enumerate(collector):
        steps += data.numel()
        bar.update(data.numel())
        with torch.no_grad():
            gae(data)
        eps = _episodes(data, t)
        warm = n_batch < args.critic_warmup
        optim.param_groups[0]["lr"] = 0.0 if warm else args.lr
        optim.param_groups[1]["lr"] = 0.0 if warm else args.std_lr
        net.episode_mode = True
        edlkf.train()
        for _ in range(args.n_epochs):
            perm = torch.randperm(eps.shape[0])
            for i in range(0, eps.shape[0], args.minibatch_episodes):
                sub = eps[perm[i : i + args.minibatch_episodes]]
                lo = loss_fn(sub)
                loss = lo["loss_critic"] if warm else lo["loss_objective"] + lo["loss_critic"]
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"non-finite PPO loss at {steps} env steps")
                optim.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(
                    [*edlkf.parameters(), net.log_std, *critic_net.parameters()], args.max_grad_norm
                )
                optim.step()
        net.episode_mode = False
        edlkf.eval()
        collector.update_policy_weights_()
        done = data["next", "done"].squeeze(-1)
        rets = data["next", "episode_reward"].squeeze(-1)[done]
        row: dict[str, float] = {
            "env_steps": steps,
            "wall_s": time.perf_counter() - t0,
            "train_episode_return": float(rets.mean()) if rets.numel() else math.nan,
            **sigma_row(),
        }
        if steps >= next_eval or steps >= args.steps:
            v = val_loss(edlkf, val, args.role)
            if v < best[0]:
                best = (v, steps, snapshot())
            row.update(val_loss=v, best_val=best[0])
            next_eval = steps + args.eval_every
        rows.append(row)
        _write_curve(curve, rows)
    bar.close()
    collector.shutdown()
    wall = time.perf_counter() - t0
    final_val = next(r["val_loss"] for r in reversed(rows) if "val_loss" in r)
    edlkf.load_state_dict(best[2])
    meta: dict[str, Any] = {
        "role": args.out_role,
        "scenario": args.scenario,
        "direction": args.role,
        "iteration": best[1],
        "val_loss": best[0],
        "training": {"kind": "rl-finetune", "from": str(src.name), "from_seed": args.train_seed},
    }
    ckpt = save_edlkf(
        out / args.out_role, edlkf, **meta, finetune={**asdict(args), "init_std": list(args.init_std)}
    )
    summary = {
        "role": args.out_role,
        "scenario": args.scenario,
        "from": f"{src.name} (training seed {args.train_seed})",
        "from_val_loss": src_meta.get("val_loss"),
        "env_steps": int(steps),
        "wall_s": wall,
        "val_loss_supervised": v0,
        "val_loss_final": final_val,
        "val_loss_best": best[0],
        "best_env_steps": best[1],
        "improved": best[1] > 0,
        "final_sigma": net.log_std.detach().exp().tolist(),
        "checkpoint": ckpt.name,
        "curve": curve.name,
    }
    atomic_write_json(out / f"{args.out_role}.summary.json", summary)
    if args.ship:
        from agents.deepkalpose import WEIGHTS_DIR, seed_dir

        dest = seed_dir(args.train_seed) if args.train_seed else WEIGHTS_DIR
        save_edlkf(dest / f"{args.scenario}_{args.out_role}", edlkf, **meta)
        _ship_curve(curve, dest / f"{args.scenario}_{args.out_role}.log.csv")
    return summary


def _ship_curve(curve: Path, dest: Path) -> None:
    """The shipped ``.log.csv`` in the supervised log's columns (iteration = env steps)."""
    from train.supervised import LOG_FIELDS

    with curve.open(newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r.get("val_loss")]
    shipped = [
        {
            "iteration": r["env_steps"],
            "val_loss": r["val_loss"],
            "best_val": r["best_val"],
            "seconds": r["wall_s"],
        }
        for r in rows
    ]
    atomic_write_csv(dest, LOG_FIELDS, shipped)


# --------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------


def _cmd(ns: argparse.Namespace) -> int:
    from rich.console import Console

    roles = ROLES if ns.role == "both" else (ns.role,)
    for role in roles:
        args = FinetuneArgs(
            scenario=ns.scenario,
            role=role,
            train_seed=ns.train_seed,
            seed=ns.seed,
            steps=ns.steps,
            n_envs=ns.n_envs,
            lr=ns.lr,
            episodes_per_env=ns.episodes_per_env,
            minibatch_episodes=ns.minibatch_episodes,
            n_epochs=ns.n_epochs,
            critic_warmup=ns.critic_warmup,
            eval_every=ns.eval_every,
            out=ns.out,
            ship=ns.ship,
            progress=not ns.no_progress,
        )
        s = finetune(args)
        verdict = (
            f"improved at {s['best_env_steps']} env steps"
            if s["improved"]
            else "no improvement: kept the supervised weights"
        )
        Console().print(
            f"[bold]{role}[/] on {args.scenario}: {s['env_steps']} env steps in {s['wall_s']:.0f} s; "
            f"held-out val loss supervised {s['val_loss_supervised']:.4f} → final "
            f"{s['val_loss_final']:.4f}, best {s['val_loss_best']:.4f} ({verdict}); wrote {args.out}"
        )
    return 0


def add_cli(subparsers: Any) -> None:
    """Add ``finetune-rl`` to ``kalpose``'s subparsers."""
    d = FinetuneArgs()
    p = subparsers.add_parser("finetune-rl", help="fine-tune a supervised EDLKF branch with torchrl PPO")
    p.add_argument("--scenario", default=d.scenario)
    p.add_argument("--role", default=d.role, choices=[*ROLES, "both"])
    p.add_argument("--train-seed", type=int, default=d.train_seed, help="shipped supervised seed to start")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--steps", type=int, default=d.steps, help="environment steps (frames)")
    p.add_argument("--n-envs", type=int, default=d.n_envs)
    p.add_argument("--lr", type=float, default=d.lr, help="EDLKF learning rate")
    p.add_argument("--episodes-per-env", type=int, default=d.episodes_per_env)
    p.add_argument("--minibatch-episodes", type=int, default=d.minibatch_episodes)
    p.add_argument("--n-epochs", type=int, default=d.n_epochs)
    p.add_argument("--critic-warmup", type=int, default=d.critic_warmup, help="critic-only batches first")
    p.add_argument("--eval-every", type=int, default=d.eval_every)
    p.add_argument("--out", default=d.out)
    p.add_argument("--ship", action="store_true", help="copy to agents/weights/SCENARIO_ROLE-rl.*")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_cmd)


if __name__ == "__main__":
    import sys

    from train.cli import main

    sys.exit(main(["finetune-rl", *sys.argv[1:]]))
