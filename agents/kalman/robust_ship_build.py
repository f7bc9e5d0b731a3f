"""Remake the shipped robust fits (``agents/params/robust_fits.json``, :mod:`agents.kalman.robust_shipped`).

After an edit of the fitting code the shipped fits are stale (``tests/agents/test_robust_shipped.py``
says so, slow); refit them as ``make_agent`` makes them, with the shipped file ignored::

    python -m agents.kalman.robust_ship_build       # every default entry (a few CPU-minutes)
    python -m agents.kalman.robust_ship_build --entries rts-robust-tuned:kitti-mono:world

A module of its own because it builds agents (``make_agent``, :class:`RobustAgent`), while the
read-only layer it writes for, :mod:`agents.kalman.robust_shipped`, is read by
:mod:`agents.fit_cache` below them.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from agents import make_agent
from agents.kalman import robust_shipped
from agents.kalman.robust_agent import RobustAgent
from kalpose_env.atomic import atomic_write_text

LOG = logging.getLogger(__name__)


def ship(entries: Sequence[tuple[str, str, str]], path: Path = robust_shipped.SHIPPED_PATH) -> dict[str, str]:
    """Fit (never read from the shipped file) every ``(agent, scenario, frame)`` as ``make_agent``
    makes it and write the fits to ``path`` atomically; returns data key -> label."""
    seen = robust_shipped._SEEN  # what robust_shipped.record noted while the agents fitted
    os.environ[robust_shipped.SHIPPED_ENV] = "off"
    fits: dict[str, Any] = {}
    labels: dict[str, str] = {}
    for agent_name, scenario, frame in entries:
        seen.clear()
        agent = make_agent(agent_name, scenario=scenario, frame=frame)
        robust: Any = agent
        while not isinstance(robust, RobustAgent):  # a frame wrapper's inner, a hybrid's base
            nxt = getattr(robust, "inner", None) or getattr(robust, "base", None)
            if nxt is None:
                raise ValueError(f"{agent_name} has no robust smoother to ship")
            robust = nxt
        _ = robust.world_model if frame == "world" else robust.model
        for key, model in seen.items():
            label = f"{agent_name} {scenario} {frame}"
            fits[key] = {"label": label, "model": robust_shipped.model_to_dict(model)}
            labels[key] = label
            LOG.info("shipping %s under %s", label, key[:12])
    doc = {
        "format": robust_shipped.FORMAT,
        "made_by": "python -m agents.kalman.robust_ship_build",
        "fits": dict(sorted(fits.items())),
    }
    atomic_write_text(path, json.dumps(doc, indent=1, allow_nan=False) + "\n")
    return labels


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m agents.kalman.robust_ship_build",
        description="Refit and ship the robust fits of agents/params/robust_fits.json.",
    )
    p.add_argument(
        "--entries",
        default=",".join(f"{a}:{s}:{f}" for a, s, f in robust_shipped.DEFAULT_ENTRIES),
        help="comma-separated agent:scenario:frame (default: %(default)s)",
    )
    ns = p.parse_args(argv)
    entries = []
    for item in ns.entries.split(","):
        parts = item.split(":")
        if len(parts) != 3:
            p.error(f"--entries: {item!r} is not agent:scenario:frame")
        entries.append((parts[0], parts[1], parts[2]))
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    labels = ship(entries)
    print(f"wrote {len(labels)} fits to {robust_shipped.SHIPPED_PATH}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
