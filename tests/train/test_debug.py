"""``kalpose debug``: the agent as it runs — both branches and the COB for a bidirectional agent,
one table in the agent's own direction for any other (no invented backward branch or COB); the
table at the terminal's width, not a forced 200 columns; the library function prints nothing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agents import make_agent
from kalpose_env.cob import end_depths
from kalpose_env.windows import build_windows
from train.cli import main
from train.debug import debug_window

PNG = b"\x89PNG\r\n\x1a\n"


def test_bidirectional_agent_shows_both_branches_and_the_cob(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    png = tmp_path / "w.png"
    argv = ["debug", "--scenario", "linear-gaussian", "--window", "3", "--agent", "deepkalpose"]
    assert main([*argv, "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "forward branch" in out and "backward branch" in out and "COB kept the" in out
    assert "COB" in out.split("mean translation error:")[1]
    assert png.read_bytes()[:8] == PNG
    assert main([*argv, "--direction", "forward"]) == 2  # it runs both; a direction makes no sense
    assert "drop --direction" in capsys.readouterr().err


def test_choice_follows_the_empirical_rule() -> None:
    ds = build_windows("kitti", "mono", split="subval")
    for i in (0, 500, 2000):
        res = debug_window(ds, i, "deepkalpose", scenario="kitti-mono")
        z0, z1 = end_depths(ds.meas[i : i + 1], ds.detected[i : i + 1])
        assert res["choice"] == float(z1[0] < z0[0])
        expect = make_agent("deepkalpose", scenario="kitti-mono").estimate(ds.subset([i]))
        np.testing.assert_allclose(res["estimate"], expect, atol=1e-5)


def test_one_direction_agents_run_their_own_direction_only(capsys: pytest.CaptureFixture[str]) -> None:
    ds = build_windows("linear-gaussian", "gaussian", split="subval")
    one = ds.subset([3])
    # A filter that takes either direction: forward by default, no backward branch, no COB.
    res = debug_window(ds, 3, "kf-cv", scenario="linear-gaussian")
    assert list(res["branches"]) == ["forward"] and "choice" not in res and "COB" not in res["errors"]
    np.testing.assert_allclose(res["estimate"], make_agent("kf-cv", scenario="linear-gaussian").estimate(one))
    back = debug_window(ds, 3, "kf-cv", direction="backward", scenario="linear-gaussian")
    assert list(back["branches"]) == ["backward"]
    np.testing.assert_allclose(
        back["estimate"], make_agent("kf-cv", scenario="linear-gaussian").estimate(one, "backward")
    )
    # A one-branch EDLKF runs the way it was trained, and refuses the other way.
    res = debug_window(ds, 3, "edlkf-backward", scenario="linear-gaussian")
    assert list(res["branches"]) == ["backward"] and "choice" not in res
    agent = make_agent("edlkf-backward", scenario="linear-gaussian")
    np.testing.assert_allclose(res["estimate"], agent.estimate(one), atol=1e-5)
    with pytest.raises(ValueError, match="runs backward only"):
        debug_window(ds, 3, "edlkf-backward", direction="forward", scenario="linear-gaussian")
    assert capsys.readouterr().out == ""  # the library function prints nothing
    assert main(["debug", "--scenario", "linear-gaussian", "--window", "3", "--agent", "kf-cv"]) == 0
    out = capsys.readouterr().out
    assert "kf-cv, forward" in out and "backward" not in out and "COB" not in out
    assert main(["debug", "--scenario", "linear-gaussian", "--window", "999999", "--agent", "raw"]) == 2


def test_table_fits_the_terminal_width(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    for width in (100, 140):
        monkeypatch.setenv("COLUMNS", str(width))
        assert (
            main(["debug", "--scenario", "linear-gaussian", "--window", "3", "--agent", "deepkalpose"]) == 0
        )
        lines = capsys.readouterr().out.splitlines()
        assert max(len(line) for line in lines) <= width, width  # was a forced 200 columns
        assert any(len(line) >= width - 5 for line in lines)  # and it does use the width


def _after_first_update(det: np.ndarray) -> np.ndarray:
    """Detected frames after each window's first detection (where a filter updates a prior)."""
    mask = det.copy()
    mask[np.arange(len(det)), np.argmax(det, axis=1)] = False
    return mask


def test_default_world_frame_agent_shows_world_frame_internals(capsys: pytest.CaptureFixture[str]) -> None:
    """Issue #29: ``kalpose debug`` on its own default agent (``kf-cv-tuned``, world frame) showed no
    prior, innovation or gain. Its trace now carries them in the world frame (labelled so), and
    they are the filter's: posterior = prior + K · innovation there, the estimate the agent's."""
    ds = build_windows("kitti", "mono", split="subval")
    one = ds.subset([500])
    assert not np.allclose(one.T_world_cam, np.eye(4))  # the camera moves in this window
    res = debug_window(ds, 500, "kf-cv-tuned", scenario="kitti-mono")
    tr = res["branches"]["forward"]
    assert res["frame"] == "world" and str(tr["coordinates"]) == "world"
    assert {"prior", "innovation", "gain", "covariance", "posterior_camera"} <= set(tr)
    upd = tr["prior"] + np.einsum("ntij,ntj->nti", tr["gain"], tr["innovation"])
    sel = _after_first_update(tr["detected"])
    assert sel.sum() > 10
    np.testing.assert_allclose(upd[sel], tr["posterior"][sel], atol=1e-9)
    assert np.all(np.linalg.eigvalsh(tr["covariance"][0]) > 0)
    want = make_agent("kf-cv-tuned", scenario="kitti-mono").estimate(one)
    np.testing.assert_allclose(res["estimate"], want, atol=1e-9)
    # the camera frame: another filter (the ego motion stays in), its internals camera-frame
    cam = debug_window(ds, 500, "kf-cv-tuned", frame="camera", scenario="kitti-mono")
    assert cam["frame"] == "camera" and "coordinates" not in cam["branches"]["forward"]
    want_cam = make_agent("kf-cv-tuned", frame="camera", scenario="kitti-mono").estimate(one)
    np.testing.assert_allclose(cam["estimate"], want_cam, atol=1e-9)
    assert not np.allclose(cam["estimate"], res["estimate"], atol=1e-3)
    # a world-frame RTS smoother backward: anchored at the stream's first frame (the last one)
    back = debug_window(ds, 500, "rts-cv-tuned", direction="backward", scenario="kitti-mono")
    want_back = make_agent("rts-cv-tuned", scenario="kitti-mono").estimate(one, "backward")
    np.testing.assert_allclose(back["estimate"], want_back, atol=1e-8)
    T_ref = back["branches"]["backward"]["T_ref_cam"]
    np.testing.assert_allclose(T_ref[0, 0], np.eye(4), atol=1e-12)
    # the command line: --frame is a checked choice; the table says which frame it is in
    argv = ["debug", "--scenario", "kitti-mono", "--window", "500"]
    assert main(argv) == 0
    assert "world frame: poses, gain and covariance" in capsys.readouterr().out.replace("\n", " ")
    assert main([*argv, "--frame", "camera"]) == 0
    assert "world frame:" not in capsys.readouterr().out
    assert main([*argv, "--frame", "moon"]) == 2
    assert "--frame" in capsys.readouterr().err


def test_world_frame_deepkalpose_branches_and_cob() -> None:
    """A bidirectional agent in the world frame: each branch in the world frame of its own stream,
    the COB on the camera-frame results: the combination is the agent's own world-frame estimate."""
    ds = build_windows("kitti", "mono", split="subval")
    res = debug_window(ds, 500, "deepkalpose", frame="world", scenario="kitti-mono")
    assert {str(t["coordinates"]) for t in res["branches"].values()} == {"world"}
    want = make_agent("deepkalpose", frame="world", scenario="kitti-mono").estimate(ds.subset([500]))
    np.testing.assert_allclose(res["estimate"], want, atol=1e-5)
