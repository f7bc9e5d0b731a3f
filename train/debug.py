"""``kalpose debug``: one window, step by step, for the forward and backward branch of an agent.

Prints a per-step table (measurement, prior, innovation, gain diagonal, posterior, ground truth,
error) for each branch, says which branch the COB kept and why, and optionally writes one figure
of the window: bird's-eye view, error per step, gain magnitudes.

Bidirectional agents expose ``debug_branches() -> (forward_agent, backward_agent, cob)``; any other
agent is run as its own forward and backward branch and combined with the paper's empirical COB.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from rich.console import Console
from rich.table import Table

from agents import make_agent
from agents.base import Agent
from kalpose_env.cob import CobFn, empirical_cob, end_depths
from kalpose_env.geometry import TRANSLATION, YAW, X, Z
from kalpose_env.windows import WindowsDataset

Trace = dict[str, npt.NDArray[Any]]


def branch_traces(agent: Agent, ds: WindowsDataset) -> tuple[Trace, Trace, CobFn]:
    """Traces of the forward and backward branch (stream order) and the COB that combines them."""
    branches = getattr(agent, "debug_branches", None)
    if callable(branches):
        fwd_agent, bwd_agent, cob = branches()
    else:
        fwd_agent, bwd_agent, cob = agent, agent, empirical_cob
    return fwd_agent.trace(ds, "forward"), bwd_agent.trace(ds, "backward"), cob


def _vec(v: npt.NDArray[Any]) -> str:
    if np.all(np.isnan(v)):
        return "–"
    return ",".join(f"{x:.2f}" for x in v[:3]) + f",{np.degrees(v[3]):.1f}°"


def branch_table(tr: Trace, title: str) -> Table:
    """A rich table of one branch of one window (index 0 of the trace)."""
    t = Table(title=title, header_style="bold", show_lines=False)
    for col in (
        "k",
        "frame",
        "det",
        "measurement x y z yaw",
        "prior",
        "innovation",
        "gain diag",
        "posterior",
        "ground truth",
        "err m",
        "err °",
    ):
        t.add_column(col, justify="right")
    nan4 = np.full(4, np.nan)
    for k in range(tr["posterior"].shape[1]):
        det = bool(tr["detected"][0, k])
        gain = tr.get("gain")
        g = "–" if gain is None else ",".join(f"{x:.2f}" for x in np.diag(gain[0, k]))
        err = tr["error"][0, k]
        t.add_row(
            str(k),
            str(int(tr["frame"][k])),
            "✓" if det else "·",
            _vec(tr["measurement"][0, k]) if det else "missed",
            _vec(tr["prior"][0, k]) if "prior" in tr else "–",
            _vec(tr["innovation"][0, k]) if "innovation" in tr and det else "–",
            g,
            _vec(tr["posterior"][0, k]),
            _vec(tr["gt"][0, k] if "gt" in tr else nan4),
            f"{np.linalg.norm(err[TRANSLATION]):.2f}",
            f"{np.degrees(abs(err[YAW])):.1f}",
        )
    return t


def cob_reason(ds: WindowsDataset, choice: float) -> str:
    """Why the empirical rule kept a branch (depth of each branch's first detected frame)."""
    z_first, z_last = end_depths(ds.meas[:1], ds.detected[:1])
    kept = "backward" if choice > 0.5 else "forward"
    return (
        f"COB kept the {kept} branch (weight of backward = {choice:.2f}): forward starts at measured "
        f"depth {z_first[0]:.1f} m, backward at {z_last[0]:.1f} m; the branch starting nearer the "
        "camera is kept (near detections are more precise and a Kalman filter is only as good as its start)."
    )


def debug_window(
    ds: WindowsDataset,
    index: int,
    agent_name: str,
    plot: str | None = None,
    console: Console | None = None,
    **agent_kwargs: Any,
) -> dict[str, Any]:
    """Print the step tables of window ``index`` and return the traces and the COB choice."""
    if not 0 <= index < ds.n_windows:
        raise ValueError(f"--window must be in [0, {ds.n_windows}), got {index}")
    console = console or Console(width=200)
    one = ds.subset([index])
    agent = make_agent(agent_name, **agent_kwargs)
    fwd, bwd, cob = branch_traces(agent, one)
    fwd_est = fwd["posterior"]
    bwd_est = np.ascontiguousarray(bwd["posterior"][:, ::-1])
    combined, choice = cob(fwd_est, bwd_est, one.meas, one.detected)
    ids = one.ids(0)
    console.print(
        f"[bold]{agent_name}[/] on window {index}: {ids['source']} sequence {ids['sequence']} track "
        f"{ids['track']} frames {ids['first_frame']}–{ids['first_frame'] + one.window - 1}, "
        f"{int(one.detected.sum())}/{one.window} detected, "
        f"depth {one.depth.min():.1f}–{one.depth.max():.1f} m"
    )
    console.print(branch_table(fwd, "forward branch (k = frame)"))
    console.print(branch_table(bwd, "backward branch (k = T-1-frame)"))
    console.print(cob_reason(one, float(choice[0])))
    errs = {
        name: float(np.linalg.norm(e[0][..., TRANSLATION] - one.gt[0][..., TRANSLATION], axis=-1).mean())
        for name, e in (("forward", fwd_est), ("backward", bwd_est), ("COB", combined))
    }
    console.print("mean translation error: " + ", ".join(f"{k} {v:.2f} m" for k, v in errs.items()))
    if plot:
        plot_window(one, fwd, bwd, combined, Path(plot), title=f"{agent_name} · window {index}")
        console.print(f"wrote {plot}")
    return {"forward": fwd, "backward": bwd, "combined": combined, "choice": float(choice[0]), "errors": errs}


def plot_window(
    ds: WindowsDataset, fwd: Trace, bwd: Trace, combined: npt.NDArray[np.float64], path: Path, title: str = ""
) -> Path:
    """One figure of a window: bird's-eye view, error per step, gain magnitudes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kalpose_env.atomic import atomic_write_bytes

    fwd_est = fwd["posterior"][0]
    bwd_est = bwd["posterior"][0][::-1]
    gt, det = ds.gt[0], ds.detected[0]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    ax = axes[0]
    ax.plot(gt[:, X], gt[:, Z], "k-", lw=2.5, label="ground truth")
    ax.plot(ds.meas[0, det, X], ds.meas[0, det, Z], "x", color="grey", label="detections")
    ax.plot(fwd_est[:, X], fwd_est[:, Z], "o-", ms=3, label="forward")
    ax.plot(bwd_est[:, X], bwd_est[:, Z], "s-", ms=3, label="backward")
    ax.plot(combined[0, :, X], combined[0, :, Z], "-", lw=2, alpha=0.6, label="COB")
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("z (m, forward)")
    ax.set_title("bird's-eye view")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1]
    k = np.arange(ds.window)
    for name, est in (("forward", fwd_est), ("backward", bwd_est), ("COB", combined[0])):
        ax.plot(k, np.linalg.norm(est[:, TRANSLATION] - gt[:, TRANSLATION], axis=-1), "o-", ms=3, label=name)
    ax.plot(k[~det], np.zeros((~det).sum()), "v", color="red", label="missed")
    ax.set_xlabel("frame index in the window")
    ax.set_ylabel("translation error (m)")
    ax.set_title("error per step")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[2]
    for name, tr, flip in (("forward", fwd, False), ("backward", bwd, True)):
        if "gain" not in tr:
            continue
        g = np.abs(np.diagonal(tr["gain"][0], axis1=-2, axis2=-1))
        g = g[::-1] if flip else g
        for j, lab in enumerate(("x", "y", "z", "yaw")):
            ax.plot(k, g[:, j], "-" if not flip else "--", label=f"{name} K[{lab}]")
    ax.set_xlabel("frame index in the window")
    ax.set_ylabel("|gain| (diagonal)")
    ax.set_title("gain magnitudes")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.suptitle(title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())
