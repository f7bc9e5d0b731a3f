"""The documentation's Python examples run as printed: the README's tour (KalPose agents under SB3's
``evaluate_policy``, PPO on KalPoseResidual-v0), and in docs/environment.md KalPoseTuning-v0 and
EDLKFModule with InitTracker and its primer, and in docs/rl.md SB3 PPO on KalPoseResidual-v0 (with 512
steps instead of 150,000; the numbers beside it come from benchmarks/rl_from_scratch.py)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _section(path: str, title: str) -> str:
    """The text of ``path`` from the heading ``title`` to the next heading of its level or above."""
    text = (ROOT / path).read_text(encoding="utf-8")
    start = text.index(title)
    level = title.split(" ")[0]
    heads = {"#" * n for n in range(2, len(level) + 1)}  # "\n# " may be a comment in a code block
    nxt = [i for i in (text.find(f"\n{h} ", start + len(title)) for h in heads) if i > 0]
    return text[start : min(nxt) if nxt else len(text)]


def _python_blocks(text: str) -> list[str]:
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    # Blocks inside a bullet are indented: strip the common indentation.
    out = []
    for b in blocks:
        lines = b.splitlines()
        pad = min((len(x) - len(x.lstrip()) for x in lines if x.strip()), default=0)
        out.append("\n".join(x[pad:] for x in lines))
    return out


def _run(code: str, name: str) -> dict[str, object]:
    scope: dict[str, object] = {"__name__": "docs_example"}
    exec(compile(code, name, "exec"), scope)  # the documentation's own examples
    return scope


def test_readme_tour_example_runs() -> None:
    blocks = _python_blocks(_section("README.md", "### 1. The environment with SB3"))
    assert len(blocks) == 1
    scope = _run(blocks[0], "README.md")
    assert scope["mean"] < 0  # type: ignore[operator]  # a return is minus a loss
    assert scope["model"].num_timesteps >= 1024  # type: ignore[attr-defined]


def test_gymnasium_sb3_torchrl_examples_run() -> None:
    blocks = _python_blocks(_section("docs/environment.md", "## Gymnasium, SB3 and torchrl"))
    assert len(blocks) == 2
    tuning = _run(blocks[0], "docs/environment.md")
    assert tuning["obs"].shape == (13,)  # type: ignore[attr-defined]
    pytest.importorskip("torchrl")
    torch_scope = _run(blocks[1], "docs/environment.md")
    assert tuple(torch_scope["data"]["action"].shape) == (20, 4)  # type: ignore[index]


def test_env_stepping_example_runs() -> None:
    blocks = _python_blocks(_section("docs/environment.md", "## Using the environment"))
    assert len(blocks) == 1
    scope = _run(blocks[0], "docs/environment.md")
    assert scope["done"] is True and "ared_pct" in scope["info"]["episode_metrics"]["detected"]  # type: ignore[index]


def test_rl_from_scratch_example_runs() -> None:
    blocks = _python_blocks(_section("docs/rl.md", "## Training RL directly on KalPose-v0"))
    assert len(blocks) == 1 and "STEPS = 150_000" in blocks[0]
    scope = _run(blocks[0].replace("STEPS = 150_000", "STEPS = 512"), "docs/rl.md")
    est, val = scope["est"], scope["val"]
    assert est.shape == val.gt.shape  # type: ignore[attr-defined]
