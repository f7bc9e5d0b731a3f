"""Bad inputs of the third review (issue #29): each was accepted silently (or deleted data) and is
now refused before any work, naming the option and why."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from agents.selffit.store import read_fit
from kalpose_env.paths import data_path
from train.cli import main

POINTRCNN = data_path("detections", "pointrcnn")


@pytest.fixture()
def dets(tmp_path: Path) -> Path:
    d = tmp_path / "parent" / "dets"
    d.mkdir(parents=True)
    shutil.copy(POINTRCNN / "0006.txt", d / "0006.txt")
    return d


def _smooth(dets: Path, out: Path, *extra: str) -> list[str]:
    return ["smooth", "--detections", str(dets), "--sequences", "6", "--out", str(out), *extra]


def test_overwrite_never_deletes_the_inputs(dets: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--out the parent of --detections with --overwrite replaced the folder whole: inputs lost."""
    parent = dets.parent
    (parent / "important.txt").write_text("keep me")
    argv = _smooth(dets, parent, "--agent", "rts-cv-tuned", "--scenario", "kitti-pointrcnn", "--overwrite")
    assert main(argv) == 2
    assert "--detections" in capsys.readouterr().err
    assert (dets / "0006.txt").is_file() and (parent / "important.txt").read_text() == "keep me"


@pytest.mark.parametrize(
    "extra, words",
    [
        (("--weights", "RUN"), "--weights RUN needs --agent"),  # was: ignored, kitti-mono fits used
        (("--agent", "raw", "--weights", "RUN"), "--weights has no effect with raw"),
        (("--agent", "kf-true", "--scenario", "linear-gaussian"), "kf-true needs a simulated"),
        (("--agent", "rts-true", "--scenario", "linear-gaussian"), "rts-true needs a simulated"),
        (("--agent", "rts-cv-tuned", "--frame", "camera", "--ego-poses", "EGO"), "--ego-poses has no effect"),
        (("--agent", "rts-cv-tuned", "--scenario", "kitti-pointrcnn", "--train-seed", "5"), "--train-seed"),
        (("--agent", "rts-cv-tuned", "--scenario", "self-fit"), "--scenario self-fit names the fits"),
    ],
)
def test_smooth_options_without_effect_are_refused(
    dets: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: tuple[str, ...], words: str
) -> None:
    run = tmp_path / "run"
    run.mkdir()
    ego = str(data_path("kitti_tracking", "ego_poses"))
    argv = [x.replace("RUN", str(run)).replace("EGO", ego) for x in extra]
    out = tmp_path / "out"
    assert main(_smooth(dets, out, *argv)) == 2
    assert words in capsys.readouterr().err
    assert not out.exists()


def test_ap_refuses_a_repeated_sequence_and_names_a_misnamed_file(
    dets: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["ap", "--detections", str(dets), "--sequences", "6", "6"]) == 2
    assert "0006 more than once" in capsys.readouterr().err
    shutil.copy(POINTRCNN / "0003.txt", dets / "3.txt")  # a misnamed file beside a good one
    assert main(["ap", "--detections", str(dets)]) == 2
    err = capsys.readouterr().err
    assert "3.txt" in err and "strict=False" not in err  # no Python keyword as a command's hint


@pytest.mark.parametrize("folder", ["label_02", "."])
def test_ap_refuses_the_labels_as_detections(folder: str, capsys: pytest.CaptureFixture[str]) -> None:
    """--detections the label folder of --gt (or its root): the labels were scored against themselves
    or refused with a message about field counts."""
    gt = data_path("kitti_tracking")
    assert main(["ap", "--gt", str(gt), "--detections", str(gt / folder)]) == 2
    assert "the labels would be scored against themselves" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("source", "scenario", "warned"),
    [
        (POINTRCNN, "synthetic-mono", True),  # a monocular scenario's noise on LiDAR files
        (POINTRCNN, "kitti-mono", True),
        (POINTRCNN, "kitti-pointrcnn", False),
        (data_path("detections", "lifted2d_rrc"), "kitti-pointrcnn", True),  # LiDAR noise, camera files
        (data_path("detections", "lifted2d_rrc"), "kitti-mono", False),
    ],
)
def test_smooth_warns_when_the_scenario_is_for_another_grade_of_detector(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, source: Path, scenario: str, warned: bool
) -> None:
    """``smooth --scenario synthetic-mono`` on LiDAR files ran with a monocular detector's noise
    without a word (the files' depth jitter tells the grades apart)."""
    d = tmp_path / "dets"
    d.mkdir()
    shutil.copy(source / "0006.txt", d / "0006.txt")
    argv = _smooth(d, tmp_path / "out", "--agent", "rts-cv-tuned", "--scenario", scenario)
    argv += ["--frame", "camera"]
    with caplog.at_level("WARNING"):
        assert main(argv) == 0
    assert ("these files look like" in caplog.text) is warned, caplog.text


@pytest.mark.parametrize(("field", "value"), [("s", -0.5), ("q", -6.0), ("rho", 1.5), ("white", -0.1)])
def test_a_stored_fit_with_an_impossible_value_is_refused(tmp_path: Path, field: str, value: float) -> None:
    from agents.selffit import fit_data, self_fit
    from agents.selffit.simulate import default_truth, simulate_axis_model
    from agents.selffit.store import write_fit

    sim = simulate_axis_model(default_truth(0.0, 1.0), n=20, t=16, seed=0)
    run = write_fit(tmp_path / "run", self_fit(fit_data(sim.meas, sim.detected), maxiter=5, tail=False))
    read_fit(run)  # as written: accepted
    path = run / "selffit.json"
    doc = json.loads(path.read_text())
    doc["params"][field][1] = value
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=f"axis parameter {field} must be"):
        read_fit(run)


def test_a_box_without_size_is_refused_naming_the_line(tmp_path: Path) -> None:
    """A negative box height was accepted and moved the AP (93.93 -> 93.55) without a word."""
    from kalpose_env.kitti import KittiFormatError, parse_kitti_file

    lines = (POINTRCNN / "0006.txt").read_text().splitlines()
    fields = lines[2].split()
    fields[10] = "-1.5"  # h
    lines[2] = " ".join(fields)
    bad = tmp_path / "0006.txt"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(KittiFormatError, match=r"0006\.txt:3: box size h, w, l = -1\.5"):
        parse_kitti_file(bad, with_score=True)


def test_detect_bounds_the_false_positive_rate(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A million false positives per frame filled the memory (killed, exit 137, no message)."""
    assert main(["detect", "--out", str(tmp_path / "d"), "--fp-per-frame", "1e6"]) == 2
    assert "--fp-per-frame: must be at most 100" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, words",
    [
        (["compare", "--agents", "raw", "--detections", "DETS"], "--detections has no effect"),
        (["compare", "--agents", "raw", "--train-seeds", "7"], "--train-seeds has no effect"),
        (["compare", "--agents", "raw", "--weights", "DETS"], "--weights has no effect"),
        (["compare", "--agents", "raw", "--train-sequences", "1", "2"], "--train-sequences has no effect"),
        (["debug", "--detections", "DETS"], "--detections has no effect"),
        (["calibrate", "--source", "synthetic", "--kitti-root", "nowhere"], "--kitti-root has no effect"),
    ],
)
def test_idle_options_of_compare_debug_calibrate_are_refused(
    dets: Path, capsys: pytest.CaptureFixture[str], argv: list[str], words: str
) -> None:
    """Each was ignored without a word (the scenario is synthetic-mono, the agents untrained)."""
    assert main([a.replace("DETS", str(dets)) for a in argv]) == 2
    assert words in capsys.readouterr().err


def test_a_lowercase_class_is_refused_not_dropped(tmp_path: Path) -> None:
    """Rows typed 'car' were dropped by smooth ('no Car detections') but scored as cars by ap."""
    from kalpose_env.kitti import KittiFormatError, parse_kitti_file

    text = (POINTRCNN / "0006.txt").read_text().replace(" Car ", " car ")
    bad = tmp_path / "0006.txt"
    bad.write_text(text)
    with pytest.raises(KittiFormatError, match=r"0006\.txt:1: object type 'car': KITTI's class names"):
        parse_kitti_file(bad, with_score=True)


def test_window_with_a_whole_track_smoother_is_refused(dets: Path, tmp_path: Path) -> None:
    argv = _smooth(dets, tmp_path / "o", "--agent", "rts-cv-tuned", "--scenario", "kitti-pointrcnn")
    assert main([*argv, "--window", "7"]) == 2
    assert main(argv) == 0  # without it: smoothed


def test_a_fits_file_without_the_scenario_names_what_it_holds(tmp_path: Path) -> None:
    """make_agent(params_path=<a self-fit run's kf_tuned.json>) said "fit of scenario None"."""
    from agents import make_agent
    from agents.kalman.params import PARAMS_PATH, read_params, write_params

    data = read_params(PARAMS_PATH)
    data["entries"] = {"kitti-pointrcnn": data["entries"]["kitti-pointrcnn"]}
    path = tmp_path / "kf_tuned.json"
    write_params(data, path)
    with pytest.raises(ValueError, match=r"holds fits of scenario\(s\) kitti-pointrcnn: pass scenario="):
        make_agent("rts-cv-tuned", params_path=str(path))
    with pytest.raises(
        ValueError, match=r"no cv/paper-rts fit of scenario 'kitti-mono' \(it holds kitti-pointrcnn\)"
    ):
        make_agent("rts-cv-tuned", params_path=str(path), scenario="kitti-mono")
    make_agent("rts-cv-tuned", params_path=str(path), scenario="kitti-pointrcnn")  # its own: loads


def test_debug_takes_the_sequences_of_a_few_files(dets: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A folder with a few sequences could not be debugged: the hint named a --sequences option that
    debug did not have."""
    argv = ["debug", "--scenario", "kitti-file", "--detections", str(dets), "--sequences", "6"]
    argv += ["--agent", "raw"]
    assert main(argv) == 0
    assert "mean translation error" in capsys.readouterr().out


def test_the_world_frame_oracle_says_it_cannot_smooth_files() -> None:
    """The world-frame wrapper showed the Agent default (True) instead of the oracle's False, so
    Table 1 would have run the oracle on files."""
    from agents import make_agent

    assert make_agent("rts-oracle", scenario="kitti-mono").smooths_files is False
    assert make_agent("rts-oracle", scenario="kitti-mono", frame="camera").smooths_files is False
    assert make_agent("rts-cv-tuned", scenario="kitti-mono").smooths_files is True


def test_smooth_warns_about_ego_poses_of_another_sequence(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Ego poses of another, longer sequence (so no frame is missing) were accepted without a word:
    PointRCNN 0008 with the poses of 0007 moves 2.3x less smoothly in that world frame than in the
    camera frame; with its own poses 0.56x."""
    d, ego = tmp_path / "dets", tmp_path / "ego"
    d.mkdir()
    ego.mkdir()
    shutil.copy(POINTRCNN / "0008.txt", d / "0008.txt")
    poses = data_path("kitti_tracking", "ego_poses")
    for own, warned in ((True, False), (False, True)):
        shutil.copy(poses / ("0008.txt" if own else "0007.txt"), ego / "0008.txt")
        out = tmp_path / f"out-{own}"
        argv = ["smooth", "--detections", str(d), "--agent", "rts-cv-tuned", "--scenario", "kitti-pointrcnn"]
        caplog.clear()
        with caplog.at_level("WARNING"):
            assert main([*argv, "--ego-poses", str(ego), "--out", str(out)]) == 0
        assert ("are the ego poses of this sequence?" in caplog.text) is warned, caplog.text
