"""``kalpose debug``: one window, step by step, as the agent runs it.

The per-step table shows measurement, prior, innovation, gain diagonal, posterior, ground truth
and error. What is tabled is what the agent does:

* a **bidirectional** agent (DeepKalPose: it has ``debug_branches() -> (forward agent, backward
  agent, COB)``) gets one table per branch, the branch its COB kept and why, and the error of
  each branch and of the combination;
* any **other** agent gets one table, in its own direction: a one-branch EDLKF runs the way it
  was trained (``edlkf-backward`` on the reversed window), a filter that takes either direction
  (Kalman filters and smoothers, ``raw``, the RL tuners) runs forward unless ``direction`` says
  otherwise; no backward branch or COB is invented for it.

:func:`debug_window` computes and returns all of it (nothing is printed: the CLI prints
:func:`report`); :func:`plot_window` draws one figure of the window: bird's-eye view (equal axis
scales), error per step, gain magnitudes.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from rich.table import Table

from agents import make_agent
from agents.base import Agent
from agents.frame import world_trace
from kalpose_env.cob import CobFn, end_depths
from kalpose_env.geometry import TRANSLATION, YAW, X, Z
from kalpose_env.windows import WindowsDataset

Trace = dict[str, npt.NDArray[Any]]


def branch_traces(agent: Agent, ds: WindowsDataset) -> tuple[Trace, Trace, CobFn]:
    """Traces of the forward and backward branch (stream order) of a bidirectional agent and the
    COB that combines them; ValueError for an agent without ``debug_branches``. A world-frame
    agent's branches run in the world frame of their own stream (:func:`agents.frame.world_trace`:
    forward anchored at the first frame, backward at the last), as its estimate does."""
    branches = getattr(agent, "debug_branches", None)
    if not callable(branches):
        raise ValueError(f"{type(agent).__name__} is not bidirectional (no debug_branches)")
    fwd_agent, bwd_agent, cob = branches()
    if agent.frame == "world":
        return world_trace(fwd_agent, ds, "forward"), world_trace(bwd_agent, ds, "backward"), cob
    return fwd_agent.trace(ds, "forward"), bwd_agent.trace(ds, "backward"), cob


def camera_posterior(tr: Trace) -> npt.NDArray[np.float64]:
    """The camera-frame estimate of a trace (stream order): ``posterior_camera`` of a world-frame
    trace, else ``posterior``."""
    return np.asarray(tr.get("posterior_camera", tr["posterior"]), dtype=np.float64)


def trace_frame(tr: Trace) -> str:
    """``"world"`` for a world-frame trace (:func:`agents.frame.world_trace`), else ``"camera"``."""
    return str(tr["coordinates"]) if "coordinates" in tr else "camera"


def agent_direction(agent: Agent, requested: str | None = None) -> str:
    """The direction a one-direction agent runs in: its own ``branch`` (one-branch EDLKF agents),
    else ``requested`` or forward. A request against the agent's own branch is refused."""
    own = getattr(agent, "branch", None)
    if own is not None and requested is not None and requested != own:
        raise ValueError(
            f"{agent.name} runs {own} only; --direction {requested} would run it on a stream it "
            "was not trained for"
        )
    return str(own or requested or "forward")


def _vec(v: npt.NDArray[Any]) -> str:
    if np.all(np.isnan(v)):
        return "–"
    return " ".join(f"{x:.2f}" for x in v[:3]) + f" {np.degrees(v[3]):.1f}°"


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
        t.add_column(col, justify="right", overflow="fold")
    nan4 = np.full(4, np.nan)
    for k in range(tr["posterior"].shape[1]):
        det = bool(tr["detected"][0, k])
        gain = tr.get("gain")
        g = "–" if gain is None else " ".join(f"{x:.2f}" for x in np.diag(gain[0, k]))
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
    plot: str | Path | None = None,
    direction: str | None = None,
    frame: str | None = None,
    **agent_kwargs: Any,
) -> dict[str, Any]:
    """The traces of window ``index`` as ``agent_name`` runs it (module doc), nothing printed.

    ``frame``: ``"camera"`` or ``"world"`` (``make_agent(frame=...)``; None: the agent's default,
    ``world`` for ``kf-cv-tuned``). In the world frame every pose column of a trace — measurement,
    prior, innovation, posterior, ground truth — and the gain and covariance are world-frame
    (:func:`agents.frame.world_trace`; ``coordinates == "world"``); ``estimate`` and the errors stay in the
    camera frame (what is scored).

    Returns ``branches`` (name → trace in that branch's stream order), ``estimate`` (1, T, 4) in
    forward time (the COB's combination for a bidirectional agent), ``errors`` (mean translation
    error per branch, and ``COB``), and for a bidirectional agent ``choice`` (the weight of the
    backward branch) and ``cob_reason``; plus ``header`` and ``plot`` (the PNG written, if any).
    """
    if not 0 <= index < ds.n_windows:
        raise ValueError(f"--window must be in [0, {ds.n_windows}), got {index}")
    one = ds.subset([index])
    agent = make_agent(agent_name, frame=frame, **agent_kwargs)
    out: dict[str, Any] = {"agent": agent_name, "frame": agent.frame}
    forward_time: dict[str, npt.NDArray[np.float64]] = {}
    if callable(getattr(agent, "debug_branches", None)):
        if direction is not None:
            raise ValueError(f"{agent_name} runs both directions and combines them; drop --direction")
        fwd, bwd, cob = branch_traces(agent, one)
        out["branches"] = {"forward": fwd, "backward": bwd}
        forward_time["forward"] = camera_posterior(fwd)
        forward_time["backward"] = np.ascontiguousarray(camera_posterior(bwd)[:, ::-1])
        combined, choice = cob(forward_time["forward"], forward_time["backward"], one.meas, one.detected)
        forward_time["COB"] = combined
        out["choice"] = float(choice[0])
        out["cob_reason"] = cob_reason(one, float(choice[0]))
        out["estimate"] = combined
    else:
        way = agent_direction(agent, direction)
        tr = agent.trace(one, way)  # type: ignore[arg-type]
        out["branches"] = {way: tr}
        post = camera_posterior(tr)
        est = post if way == "forward" else np.ascontiguousarray(post[:, ::-1])
        forward_time[way] = est
        out["estimate"] = est
    out["errors"] = {
        name: float(np.linalg.norm(e[0][..., TRANSLATION] - one.gt[0][..., TRANSLATION], axis=-1).mean())
        for name, e in forward_time.items()
    }
    ids = one.ids(0)
    out["header"] = (
        f"{agent_name} on window {index}: {ids['source']} sequence {ids['sequence']} track "
        f"{ids['track']} frames {ids['first_frame']}–{ids['first_frame'] + one.window - 1}, "
        f"{int(one.detected.sum())}/{one.window} detected, "
        f"depth {one.depth.min():.1f}–{one.depth.max():.1f} m; filtered in the {agent.frame} frame"
    )
    if plot:
        out["plot"] = plot_window(
            one, out["branches"], forward_time, Path(plot), title=f"{agent_name} · window {index}"
        )
    return out


def report(result: dict[str, Any]) -> list[Any]:
    """What ``kalpose debug`` prints for a :func:`debug_window` result: rich renderables in order."""
    parts: list[Any] = [result["header"]]
    for name, tr in result["branches"].items():
        order = "k = frame" if name == "forward" else "k = T-1-frame"
        title = f"{name} branch ({order})" if "choice" in result else f"{result['agent']}, {name} ({order})"
        if trace_frame(tr) == "world":
            first = "first" if name == "forward" else "last"
            title += f"; world frame: poses, gain and covariance in the camera frame of the {first} frame"
        parts.append(branch_table(tr, title))
    if "cob_reason" in result:
        parts.append(result["cob_reason"])
    parts.append(
        "mean translation error: " + ", ".join(f"{k} {v:.2f} m" for k, v in result["errors"].items())
    )
    if "plot" in result:
        parts.append(f"wrote {result['plot']}")
    return parts


#: Line styles of the estimates in :func:`plot_window` (the COB on top, thick and dashed).
STYLES: dict[str, dict[str, Any]] = {
    "forward": {"color": "#1f77b4", "marker": "o", "ms": 3, "lw": 1.2},
    "backward": {"color": "#ff7f0e", "marker": "s", "ms": 3, "lw": 1.2},
    "COB": {"color": "#9467bd", "ls": "--", "lw": 2.6, "zorder": 5},
}

#: Colours of the gain components x, y, z, yaw (apart from the branch colours).
GAIN_COLORS = ("#17becf", "#bcbd22", "#8c564b", "#e377c2")


def plot_window(
    ds: WindowsDataset,
    branches: dict[str, Trace],
    estimates: dict[str, npt.NDArray[np.float64]],
    path: Path,
    title: str = "",
) -> Path:
    """One figure of a window: bird's-eye view (equal scales on both axes), error per step (lower
    is better) and gain magnitudes; ``branches`` are traces in stream order, ``estimates``
    (1, T, 4) in forward time by label (a branch, or ``COB``). Legends sit below the panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kalpose_env.atomic import atomic_write_bytes

    gt, det = ds.gt[0], ds.detected[0]
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.6))
    ax = axes[0]
    ax.plot(gt[:, X], gt[:, Z], "k-", lw=3, alpha=0.8, label="ground truth")
    ax.plot(ds.meas[0, det, X], ds.meas[0, det, Z], "x", color="grey", ms=7, label="detections")
    for name, est in estimates.items():
        style = STYLES.get(name, {"color": "#1f77b4", "marker": "o", "ms": 3, "lw": 1.2})
        ax.plot(est[0, :, X], est[0, :, Z], label=name, **style)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("z (m, forward)")
    ax.set_title("bird's-eye view (equal scales)")
    ax.grid(alpha=0.3)
    ax = axes[1]
    k = np.arange(ds.window)
    for name, est in estimates.items():
        style = STYLES.get(name, {"color": "#1f77b4", "marker": "o", "ms": 3, "lw": 1.2})
        err = np.linalg.norm(est[0][:, TRANSLATION] - gt[:, TRANSLATION], axis=-1)
        ax.plot(k, err, label=name, **style)
    if (~det).any():
        ax.plot(k[~det], np.zeros((~det).sum()), "v", color="red", ms=7, clip_on=False, label="missed frame")
    ax.set_ylim(bottom=0)
    ax.set_xlabel("frame index in the window")
    ax.set_ylabel("translation error (m) — lower is better")
    ax.set_title("error per step")
    ax.grid(alpha=0.3)
    ax = axes[2]
    drawn = False
    for name, tr in branches.items():
        if "gain" not in tr:
            continue
        g = np.abs(np.diagonal(tr["gain"][0], axis1=-2, axis2=-1))
        g = g[::-1] if name == "backward" else g
        for j, lab in enumerate(("x", "y", "z", "yaw")):  # colour: the component; dashes: backward
            ls = "--" if name == "backward" else "-"
            ax.plot(k, g[:, j], ls, color=GAIN_COLORS[j], label=f"{name} K[{lab}]")
        drawn = True
    if not drawn:
        ax.text(0.5, 0.5, "this agent has no gain", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("frame index in the window")
    ax.set_ylabel("|gain| (diagonal)")
    ax.set_title("gain magnitudes")
    ax.grid(alpha=0.3)
    for ax in axes:
        handles, labels = ax.get_legend_handles_labels()
        if handles:
            ax.legend(handles, labels, fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3)
    fig.suptitle(title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())
