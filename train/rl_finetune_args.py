"""The arguments of ``kalpose finetune-rl`` (:func:`train.rl_finetune.finetune`), in a module of their
own so that building the CLI's parser reads their defaults without importing torch."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

ROLES: Final[tuple[str, ...]] = ("forward", "backward")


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
    reward: str = "paper"
    """KalPose-v0 reward: ``paper`` (outputs ``ROLE-rl``), ``iou3d`` or ``acc`` (``ROLE-rl-REWARD``);
    model selection reads the held-out paper loss or miss rate (:func:`val_loss`)."""

    @property
    def out_role(self) -> str:
        return f"{self.role}-rl" if self.reward == "paper" else f"{self.role}-rl-{self.reward}"
