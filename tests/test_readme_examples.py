"""The README's Python examples for RL users run as printed: KalPose-v0 stepping, KalPoseTuning-v0,
EDLKFModule with InitTracker and its primer, and SB3 PPO on KalPoseResidual-v0 (with 512 steps
instead of 150,000; the numbers beside it come from benchmarks/rl_from_scratch.py)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text(encoding="utf-8")


def _section(title: str) -> str:
    start = README.index(title)
    level = title.split(" ")[0]
    nxt = [i for i in (README.find(f"\n{h} ", start + len(title)) for h in ("##", level)) if i > 0]
    return README[start : min(nxt) if nxt else len(README)]


def _python_blocks(text: str) -> list[str]:
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    # Blocks inside a bullet are indented: strip the common indentation.
    out = []
    for b in blocks:
        lines = b.splitlines()
        pad = min((len(x) - len(x.lstrip()) for x in lines if x.strip()), default=0)
        out.append("\n".join(x[pad:] for x in lines))
    return out


def _run(code: str) -> dict[str, object]:
    scope: dict[str, object] = {"__name__": "readme_example"}
    exec(compile(code, "README.md", "exec"), scope)  # the README's own examples
    return scope


def test_gymnasium_sb3_torchrl_examples_run() -> None:
    blocks = _python_blocks(_section("### Gymnasium, SB3 and torchrl"))
    assert len(blocks) == 2
    tuning = _run(blocks[0])
    assert tuning["obs"].shape == (13,)  # type: ignore[attr-defined]
    pytest.importorskip("torchrl")
    torch_scope = _run(blocks[1])
    assert tuple(torch_scope["data"]["action"].shape) == (20, 4)  # type: ignore[index]


def test_rl_from_scratch_example_runs() -> None:
    blocks = _python_blocks(_section("## Training RL directly on KalPose-v0"))
    assert len(blocks) == 1 and "STEPS = 150_000" in blocks[0]
    scope = _run(blocks[0].replace("STEPS = 150_000", "STEPS = 512"))
    est, val = scope["est"], scope["val"]
    assert est.shape == val.gt.shape  # type: ignore[attr-defined]
