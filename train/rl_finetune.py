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
3. Actor — a Gaussian around the EDLKF estimate, N(μ_θ = EDLKF estimate x̂_k, diag σ²) with
   learned σ (:mod:`train.rl_finetune_policy`). The filter's own recursion carries x̂_k (never the
   sampled a_k), so an action changes only its own reward: a contextual bandit per frame, γ = 0.
   The objective E_ε[−ℓ(μ + σε, gt)] is the supervised loss ℓ smoothed by the exploration noise,
   so RL can at best match a gradient the supervised trainer already had exactly; what it adds is
   that it optimises the reward of the env as streamed. In the PPO update the actor replays each
   collected episode as a whole window: exact back-propagation through the recursion, not a
   one-step truncation.
4. Critic — an MLP on what the env shows at the frame predicting the frame's reward
   (:class:`~train.rl_finetune_policy.CriticNet`).
5. ``Collector`` → ``GAE(γ=0)`` → ``ClipPPOLoss`` on whole episodes; every ``eval_every`` frames
   the deterministic policy (μ) is scored on the held-out tracks; the checkpoint kept is the best
   of that curve *including step 0 = the supervised weights*, so the result file says honestly
   whether RL improved anything (``best_env_steps`` 0 means it did not).

Hit-or-miss rewards (``--reward iou3d|acc``, KalPose-v0's ``reward=``): the env pays 1 per frame whose
action is a hit (3D IoU > 0.7 with the frame's true box size; or yaw error < π/18 and relative
translation error < 5 %), else 0. With γ = 0 each action's advantage is its own frame's hit minus the
critic's E[hit]: PPO pushes μ toward the perturbations μ + σε that hit, which no supervised gradient
can do (the indicator is flat almost everywhere). This needs σ large enough that a perturbation can
flip a hit: the default ``init_std`` (0.3 m, 0.05 m, 0.6 m, 0.05 rad) is the order of the mono
errors, where a lateral offset of ~0.15 m or a depth offset of ~0.4 m already drops a car's 3D IoU
below 0.7. Model selection then reads the held-out miss rate ``1 − hit rate`` (all frames, as the
reward), and the outputs are ``ROLE-rl-REWARD.*`` (agents ``edlkf-forward-rl-iou3d``, ...).

Outputs (``--out DIR``): ``ROLE-rl.safetensors/.json`` (an EDLKF checkpoint any EDLKF agent loads),
``ROLE-rl.log.csv`` (the curve), ``ROLE-rl.summary.json``. ``--ship`` copies the checkpoint to
``agents/weights/SCENARIO_ROLE-rl.*`` (agents ``edlkf-forward-rl``, ``edlkf-backward-rl``,
``deepkalpose-rl``).

``import torchrl`` switches multiprocessing to spawn: torchrl is imported inside the functions.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Final

import torch
from torch import Tensor

from agents.edlkf import EDLKF
from kalpose_env.atomic import atomic_write_csv, atomic_write_json
from kalpose_env.geometry import POSE_DIM
from kalpose_env.windows import WindowsDataset
from train.rl_common import whole_batches
from train.rl_finetune_args import ROLES, FinetuneArgs
from train.rl_finetune_policy import CriticNet, GaussianEDLKF, build_actor, build_critic
from train.supervised import LOG_FIELDS, Batchable, TrainArgs, mean_loss, split_by_track, training_windows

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


def check_args(args: FinetuneArgs) -> None:
    """Raise ValueError naming the bad argument."""
    if args.role not in ROLES:
        raise ValueError(f"unknown role {args.role!r}; valid: {', '.join(ROLES)}")
    from kalpose_env.metrics import check_reward

    check_reward(args.reward)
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
    ds = training_windows(TrainArgs(scenario=args.scenario, max_windows=args.max_windows))
    return split_by_track(ds, args.val_fraction, args.train_seed)


def val_loss(model: EDLKF, ds: WindowsDataset, direction: str, reward: str = "paper") -> float:
    """Model-selection loss of the deterministic EDLKF over ``ds`` streamed in ``direction``: the paper
    loss for ``reward="paper"``, else the miss rate ``1 − mean frame_reward`` over all frames."""
    if reward == "paper":
        return mean_loss(model, Batchable.of(ds, direction))
    from kalpose_env.metrics import frame_reward

    d = ds.reversed() if direction == "backward" else ds
    data = Batchable.of(ds, direction)
    was = model.training
    model.eval()
    with torch.no_grad():
        est = torch.cat(
            [model(data.meas[i : i + 2048], data.det[i : i + 2048]) for i in range(0, len(data), 2048)]
        )
    model.train(was)
    hits = frame_reward(reward, est.double().numpy(), d.gt, d.dims)
    return float(1.0 - hits.mean())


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
        return GymEnv(
            "KalPose-v0",
            dataset=train,
            direction=args.role,
            context=context,
            sampling="random",
            reward=args.reward,
        )

    env = TransformedEnv(SerialEnv(args.n_envs, one), Compose(InitTracker(), RewardSum()))
    env.append_transform(EDLKFModule(edlkf).make_tensordict_primer())
    env.set_seed(args.seed)
    return env


# --------------------------------------------------------------------------------------------
# 3–5. actor and critic (train.rl_finetune_policy) → collector → PPO → model selection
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
    total = whole_batches(
        args.steps,
        frames,
        "frames",
        f"--n-envs {args.n_envs} × --episodes-per-env {args.episodes_per_env} × T {t}",
    )
    collector = _collector_class()(env, actor, frames_per_batch=frames, total_frames=total, split_trajs=False)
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
    v0 = val_loss(edlkf, val, args.role, args.reward)
    best: tuple[float, int, dict[str, Tensor]] = (v0, 0, snapshot())
    rows: list[dict[str, float]] = [
        {"env_steps": 0, "wall_s": 0.0, "val_loss": v0, "best_val": v0, **sigma_row()}
    ]
    curve = out / f"{args.out_role}.log.csv"
    _write_curve(curve, rows)
    steps, next_eval = 0, args.eval_every
    bar = tqdm(total=total, disable=not args.progress, desc=f"finetune-rl {args.role}", unit="frame")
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
        if steps >= next_eval or steps >= total:
            v = val_loss(edlkf, val, args.role, args.reward)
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
        "training": {
            "kind": "rl-finetune",
            "from": str(src.name),
            "from_seed": args.train_seed,
            "reward": args.reward,
        },
    }
    ckpt = save_edlkf(
        out / args.out_role, edlkf, **meta, finetune={**asdict(args), "init_std": list(args.init_std)}
    )
    summary = {
        "role": args.out_role,
        "scenario": args.scenario,
        "reward": args.reward,
        "from": f"{src.name} (training seed {args.train_seed})",
        "from_val_loss": src_meta.get("val_loss"),
        "env_steps": int(steps),
        "steps_requested": int(args.steps),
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
