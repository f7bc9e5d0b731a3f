"""KITTI AP: the official devkit's numbers (reference.json), a literal transcription of the devkit's
loops on random crowded scenes, closed forms of the curve quirks, input layouts and errors."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pytest

from kalpose_env.ap_inputs import load_eval_set, load_object_dirs
from kalpose_env.boxes import bev_iou, image_iou, iou3d
from kalpose_env.kitti import KittiFormatError
from kalpose_env.kitti_ap import RESULT_KEYS, evaluate, evaluate_kitti_ap, get_thresholds
from kalpose_env.paths import data_root, kitti_root

DATA = data_root()
AP_REF = DATA / "ap_reference"
POINTRCNN = DATA / "detections" / "pointrcnn"
KITTI = kitti_root()
TOL = 0.01  # AP points


def _reference() -> dict:
    path = AP_REF / "reference.json"
    if not path.is_file():
        pytest.fail(f"AP reference needed by the tests is missing at {path}")
    return json.loads(path.read_text())


def _worst_diff(got: dict, ref: dict) -> float:
    worst = 0.0
    for proto in ("R40", "R11"):
        assert set(got[proto]) == set(ref[proto])
        for key, vals in ref[proto].items():
            worst = max(worst, *(abs(a - b) for a, b in zip(got[proto][key], vals, strict=True)))
    return worst


@pytest.mark.parametrize("fixture", ["tiny", "seq_0006", "seq_0008", "noisy_0006", "noisy_0008"])
def test_reference_object_format(fixture):
    ref = _reference()[fixture]
    es = load_eval_set(AP_REF / ref["gt"], AP_REF / ref["detections"])
    assert es.n_images == ref["n_frames"]
    got = evaluate(es).to_dict()
    assert _worst_diff(got, ref) < TOL


@pytest.mark.parametrize(("fixture", "seq"), [("seq_0006", 6), ("seq_0008", 8)])
def test_reference_tracking_files(fixture, seq):
    """The same numbers straight from label_02 and the PointRCNN tracking result files: the tracking
    DontCare fields are rewritten and every frame of the sequence is an image."""
    ref = _reference()[fixture]
    es = load_eval_set(KITTI, POINTRCNN, [seq])
    assert es.n_images == ref["n_frames"]
    dc = es.gt_box[es.gt_dontcare]
    assert len(dc) > 0
    np.testing.assert_array_equal(dc, np.tile([-1000, -1000, -1000, -1, -1, -1, -10], (len(dc), 1)))
    assert _worst_diff(evaluate(es).to_dict(), ref) < TOL


# ---------------------------------------------------------------------------------------------------
# a literal transcription of evaluate_object.cpp (cleanData, computeStatistics, getThresholds,
# eval_class) as the oracle of the vectorised matching

MIN_H, MAX_OCC, MAX_TR = (40, 25, 25), (0, 1, 2), (0.15, 0.3, 0.5)
NO_DET = -10000000


def _clean(gts, dets, diff):
    ig_gt, n_gt = [], 0
    for g in gts:
        height = g["bbox"][3] - g["bbox"][1]
        t = g["type"].lower()
        valid = 1 if t == "car" else 0 if t == "van" else -1
        ignore = g["occ"] > MAX_OCC[diff] or g["trunc"] > MAX_TR[diff] or height <= MIN_H[diff]
        if valid == 1 and not ignore:
            ig_gt.append(0)
            n_gt += 1
        elif valid == 0 or (ignore and valid == 1):
            ig_gt.append(1)
        else:
            ig_gt.append(-1)
    dc = [i for i, g in enumerate(gts) if g["type"].lower() == "dontcare"]
    ig_det = []
    for d in dets:
        valid = 1 if d["type"].lower() == "car" else -1
        height = int(abs(d["bbox"][1] - d["bbox"][3]))
        ig_det.append(1 if height < MIN_H[diff] else 0 if valid == 1 else -1)
    return ig_gt, dc, ig_det, n_gt


def _statistics(gts, dets, dc, ig_gt, ig_det, compute_fp, ov, ov_dc, thr, thresh=0.0):
    tp = fp = fn = 0
    v = []
    assigned = [False] * len(dets)
    ign_thr = [compute_fp and d["score"] < thresh for d in dets]
    for i in range(len(gts)):
        if ig_gt[i] == -1:
            continue
        det_idx, valid, max_ov, ass_ign = -1, NO_DET, 0.0, False
        for j in range(len(dets)):
            if ig_det[j] == -1 or assigned[j] or ign_thr[j]:
                continue
            o = ov[j][i]
            if not compute_fp and o > thr and dets[j]["score"] > valid:
                det_idx, valid = j, dets[j]["score"]
            elif compute_fp and o > thr and (o > max_ov or ass_ign) and ig_det[j] == 0:
                max_ov, det_idx, valid, ass_ign = o, j, 1, False
            elif compute_fp and o > thr and valid == NO_DET and ig_det[j] == 1:
                det_idx, valid, ass_ign = j, 1, True
        if valid == NO_DET and ig_gt[i] == 0:
            fn += 1
        elif valid != NO_DET and (ig_gt[i] == 1 or ig_det[det_idx] == 1):
            assigned[det_idx] = True
        elif valid != NO_DET:
            tp += 1
            v.append(dets[det_idx]["score"])
            assigned[det_idx] = True
    if compute_fp:
        for j in range(len(dets)):
            if not (assigned[j] or ig_det[j] == -1 or ig_det[j] == 1 or ign_thr[j]):
                fp += 1
        nstuff = 0
        for i in dc:
            for j in range(len(dets)):
                if assigned[j] or ig_det[j] in (-1, 1) or ign_thr[j]:
                    continue
                if ov_dc[j][i] > thr:
                    assigned[j] = True
                    nstuff += 1
        fp -= nstuff
    return tp, fp, fn, v


def _get_thresholds(v, n_gt):
    v = sorted(v, reverse=True)
    t, current = [], 0.0
    for i in range(len(v)):
        l_recall = (i + 1) / n_gt
        r_recall = (i + 2) / n_gt if i < len(v) - 1 else l_recall
        if (r_recall - current) < (current - l_recall) and i < len(v) - 1:
            continue
        t.append(v[i])
        current += 1.0 / 40.0
    return t


def _eval_class(images, overlaps, thr, diff):
    n_gt, v, cleaned = 0, [], []
    for (gts, dets), (ov, ov_dc) in zip(images, overlaps, strict=True):
        ig_gt, dc, ig_det, n = _clean(gts, dets, diff)
        n_gt += n
        cleaned.append((ig_gt, dc, ig_det))
        v += _statistics(gts, dets, dc, ig_gt, ig_det, False, ov, ov_dc, thr)[3]
    thresholds = _get_thresholds(v, n_gt)
    tp = np.zeros(len(thresholds))
    fp = np.zeros(len(thresholds))
    for (gts, dets), (ov, ov_dc), (ig_gt, dc, ig_det) in zip(images, overlaps, cleaned, strict=True):
        for t, thresh in enumerate(thresholds):
            a, b, _, _ = _statistics(gts, dets, dc, ig_gt, ig_det, True, ov, ov_dc, thr, thresh)
            tp[t] += a
            fp[t] += b
    precision = np.zeros(41)
    for i in range(len(thresholds)):
        precision[i] = tp[i] / (tp[i] + fp[i])
    for i in range(len(thresholds)):
        precision[i] = precision[i:].max()
    return precision


def _geometry(objs, metric):
    if metric == "2d":
        return np.array([o["bbox"] for o in objs]).reshape(-1, 4)
    return np.array([o["box"] for o in objs]).reshape(-1, 7)


def _overlaps(gts, dets, metric):
    """ov[j][i] = overlap(det j, gt i); ov_dc[j][i] = intersection / det j's own area or volume."""
    g, d = _geometry(gts, metric), _geometry(dets, metric)
    if metric == "2d":
        iou = image_iou(d, g)
        area_d = (d[:, 2] - d[:, 0]) * (d[:, 3] - d[:, 1])
        area_g = (g[:, 2] - g[:, 0]) * (g[:, 3] - g[:, 1])
    elif metric == "bev":
        iou = bev_iou(d, g)
        area_d, area_g = d[:, 4] * d[:, 5], g[:, 4] * g[:, 5]
    else:
        iou = iou3d(d, g)
        area_d, area_g = d[:, 3] * d[:, 4] * d[:, 5], g[:, 3] * g[:, 4] * g[:, 5]
    # IoU = I / (A_d + A_g − I)  ⇒  I = IoU (A_d + A_g) / (1 + IoU)
    inter = iou * (area_d[:, None] + area_g[None, :]) / (1 + iou)
    ov_dc = np.where(area_d[:, None] > 0, inter / np.where(area_d > 0, area_d, 1)[:, None], 0.0)
    return iou, ov_dc


def _random_scene(rng, n_images):
    """Crowded images: clusters of overlapping cars, vans, pedestrians and DontCare regions (some with a
    real 3D box), duplicate and mistyped detections, tied scores, boxes near the height limits."""
    images = []
    for _ in range(n_images):
        gts, dets = [], []
        for _ in range(rng.integers(1, 4)):
            u, v = rng.uniform(100, 1100), rng.uniform(150, 250)
            x, z = rng.uniform(-10, 10), rng.uniform(8, 50)
            for _ in range(rng.integers(1, 5)):
                kind = rng.choice(["Car", "Car", "Car", "Van", "Pedestrian", "DontCare"])
                w2d, h2d = (
                    rng.uniform(30, 120),
                    rng.choice([rng.uniform(15, 90), rng.uniform(40, 90), 40.0, 25.0, 40.5]),
                )
                cu, cv = u + rng.normal(0, 15), v + rng.normal(0, 8)
                bbox = [cu - w2d / 2, cv - h2d / 2, cu + w2d / 2, cv + h2d / 2]
                b3 = [x + rng.normal(0, 1), 1.6 + rng.normal(0, 0.1), z + rng.normal(0, 1.5), 1.5, 1.7, 4.0]
                b3.append(rng.uniform(-np.pi, np.pi))
                if kind == "DontCare":
                    bbox = [bbox[0] - 40, bbox[1] - 20, bbox[2] + 40, bbox[3] + 20]
                    if rng.random() < 0.5:
                        b3 = [-1000, -1000, -1000, -1, -1, -1, -10]
                    else:
                        b3[3:6] = [3.0, 6.0, 9.0]
                    gts.append({"type": kind, "trunc": -1, "occ": -1, "bbox": bbox, "box": b3})
                    continue
                gts.append(
                    {
                        "type": kind,
                        "trunc": float(rng.choice([0.0, 0.0, 0.1, 0.15, 0.2, 0.4, 0.6])),
                        "occ": int(rng.choice([0, 0, 0, 1, 2, 3])),
                        "bbox": bbox,
                        "box": b3,
                    }
                )
                for _ in range(int(rng.random() < 0.85) + int(rng.random() < 0.3)):
                    dt = rng.choice(["Car"] * 8 + ["Van", "Pedestrian"])
                    db = [c + rng.normal(0, 6) for c in bbox]
                    d3 = [*(np.array(b3[:6]) + rng.normal(0, [0.3, 0.1, 0.5, 0.1, 0.1, 0.2])), b3[6]]
                    d3[6] = b3[6] + rng.normal(0, 0.3)
                    dets.append({"type": dt, "bbox": db, "box": d3, "score": round(rng.uniform(-1, 1), 1)})
        for _ in range(rng.integers(0, 3)):  # false positives, some inside DontCare regions
            src = gts[rng.integers(len(gts))]
            db = [c + rng.normal(0, 20) for c in src["bbox"]]
            d3 = [*(np.array(src["box"][:3]) + rng.normal(0, 2, 3)), 1.5, 1.7, 4.0, rng.uniform(-3, 3)]
            dets.append({"type": "Car", "bbox": db, "box": d3, "score": round(rng.uniform(-1, 1), 1)})
        images.append((gts, dets))
    return images


def _write_object_dirs(images, root: Path):
    gt_dir, det_dir = root / "gt", root / "det"
    gt_dir.mkdir()
    det_dir.mkdir()
    for k, (gts, dets) in enumerate(images):

        def fmt(vals):
            return " ".join(f"{x:.6f}" for x in vals)

        (gt_dir / f"{k:06d}.txt").write_text(
            "".join(
                f"{g['type']} {g['trunc']:.2f} {g['occ']} 0.0 {fmt(g['bbox'])} "
                f"{fmt(g['box'][3:6])} {fmt(g['box'][:3])} {g['box'][6]:.6f}\n"
                for g in gts
            )
        )
        (det_dir / f"{k:06d}.txt").write_text(
            "".join(
                f"{d['type']} -1 -1 0.0 {fmt(d['bbox'])} {fmt(d['box'][3:6])} {fmt(d['box'][:3])} "
                f"{d['box'][6]:.6f} {d['score']:.1f}\n"
                for d in dets
            )
        )
    return gt_dir, det_dir


def _read_back(gt_dir: Path, det_dir: Path):
    """The images as written (rounded to the file's decimals), in the oracle's dict form."""
    images = []
    for f in sorted(gt_dir.glob("*.txt")):
        gts, dets = [], []
        for line in f.read_text().splitlines():
            p = line.split()
            v = [float(x) for x in p[1:]]
            box = [v[10], v[11], v[12], v[7], v[8], v[9], v[13]]
            gts.append({"type": p[0], "trunc": v[0], "occ": int(v[1]), "bbox": v[3:7], "box": box})
        for line in (det_dir / f.name).read_text().splitlines():
            p = line.split()
            v = [float(x) for x in p[1:]]
            box = [v[10], v[11], v[12], v[7], v[8], v[9], v[13]]
            dets.append({"type": p[0], "bbox": v[3:7], "box": box, "score": v[14]})
        images.append((gts, dets))
    return images


@pytest.mark.parametrize("seed", [0, 1])
def test_matches_literal_devkit_loops(tmp_path, seed):
    rng = np.random.default_rng(seed)
    gt_dir, det_dir = _write_object_dirs(_random_scene(rng, 150), tmp_path)
    images = _read_back(gt_dir, det_dir)
    result = evaluate(load_object_dirs(gt_dir, det_dir))
    n_multi = 0
    for key in RESULT_KEYS:
        metric, thr = key.split("@")
        overlaps = [_overlaps(g, d, metric) for g, d in images]
        n_multi += sum(int(((o[0] > float(thr)).sum(axis=1) > 1).sum()) for o in overlaps)
        for diff in range(3):
            expected = _eval_class(images, overlaps, float(thr), diff)
            np.testing.assert_allclose(
                result.precision[key][diff], expected, atol=1e-12, err_msg=f"{key} {diff}"
            )
    assert result.n_gt[0] > 41  # the easy curves use all 41 slots
    assert n_multi > 20  # the scenes do exercise detections that are candidates of several boxes


# ---------------------------------------------------------------------------------------------------
# closed forms of the curve


def test_get_thresholds_closed_forms():
    # 40 true positives of 40 cars: every score becomes a threshold (recall steps of exactly 1/40)
    assert len(get_thresholds(np.linspace(1, 0, 40), 40)) == 40
    # 80 of 80: scores 1, 2, 4, 6, …, 80 (in rank) → 41 thresholds
    t = get_thresholds(np.arange(80, 0, -1.0), 80)
    np.testing.assert_array_equal(t, [80, 79, *np.arange(77, 0, -2.0)])
    assert get_thresholds(np.zeros(0), 10).shape == (0,)


def _perfect_image_dirs(root: Path, n_cars: int):
    """n_cars images of one easy car each, detected exactly."""
    gt_dir, det_dir = root / "gt", root / "det"
    gt_dir.mkdir()
    det_dir.mkdir()
    for k in range(n_cars):
        body = "0.00 0 0.0 100 100 200 200 1.5 1.7 4.0 0.0 1.6 20.0 0.0"
        (gt_dir / f"{k:06d}.txt").write_text(f"Car {body}\n")
        (det_dir / f"{k:06d}.txt").write_text(
            f"Car -1 -1 0.0 100 100 200 200 1.5 1.7 4.0 0.0 1.6 20.0 0.0 {k}\n"
        )
    return gt_dir, det_dir


def test_perfect_detections_of_40_cars(tmp_path):
    """The devkit's slot-per-threshold array: 40 thresholds fill entries 0…39, entry 40 stays 0, so
    R40 = 39/40 and R11 = 10/11 although every detection is right."""
    res = evaluate_kitti_ap(*_perfect_image_dirs(tmp_path, 40)).to_dict()
    for key in RESULT_KEYS:
        assert res["R40"][key] == pytest.approx([97.5] * 3)
        assert res["R11"][key] == pytest.approx([100 * 10 / 11] * 3)


# ---------------------------------------------------------------------------------------------------
# tracking inputs


def _tracking_root(root: Path, label_lines, det_lines, seqmap=None):
    (root / "label_02").mkdir(parents=True)
    (root / "label_02" / "0000.txt").write_text("".join(x + "\n" for x in label_lines))
    det = root / "det"
    det.mkdir()
    (det / "0000.txt").write_text("".join(x + "\n" for x in det_lines))
    if seqmap is not None:
        (root / "splits").mkdir()
        (root / "splits" / "training.seqmap").write_text(f"0000 empty 000000 {seqmap:06d}\n")
    return root, det


CAR_LABEL = "0 1 Car 0 0 0.0 100 100 200 200 1.5 1.7 4.0 0.0 1.6 20.0 0.0"
TRACKING_DC = "0 -1 DontCare -1 -1 -10 500 100 700 200 -1000 -1000 -1000 -10 -1 -1 -1"
TP_DET = "0 -1 Car -1 -1 0.0 100 100 200 200 1.5 1.7 4.0 0.0 1.6 20.0 0.0 0.5"
# a BEV/3D false positive (far from the car) whose image box lies in no DontCare region
FP_DET = "0 -1 Car -1 -1 0.0 900 100 1000 200 1.5 1.7 4.0 8.0 1.6 40.0 0.0 0.9"


def test_tracking_dontcare_does_not_hide_bev_false_positives(tmp_path):
    """Read as-is, the tracking DontCare (h w l = −1000 at x z = −10 −1) would be a 1000 m square
    covering the false positive in BEV; rewritten, the false positive counts: one threshold (n_gt = 1)
    with precision 1/2, so R11 = 0.5/11."""
    root, det = _tracking_root(tmp_path, [CAR_LABEL, TRACKING_DC], [TP_DET, FP_DET])
    res = evaluate_kitti_ap(root, det, [0]).to_dict()
    for key in ("bev@0.7", "3d@0.7", "2d@0.7"):
        assert res["R11"][key] == pytest.approx([100 * 0.5 / 11] * 3)
        assert res["R40"][key] == pytest.approx([0.0] * 3)


def test_tracking_frames_without_lines_are_images(tmp_path):
    det_lines = [TP_DET, FP_DET.replace("0 -1 Car", "4 -1 Car", 1)]
    root, det = _tracking_root(tmp_path / "a", [CAR_LABEL], det_lines)
    assert load_eval_set(root, det, [0]).n_images == 5  # last frame seen + 1
    root, det = _tracking_root(tmp_path / "b", [CAR_LABEL], det_lines, seqmap=9)
    es = load_eval_set(root, det, [0])
    assert es.n_images == 9
    np.testing.assert_array_equal(es.det_image, [0, 4])
    root, det = _tracking_root(tmp_path / "c", [CAR_LABEL], det_lines, seqmap=3)
    with pytest.raises(KittiFormatError, match=r"0000\.txt: frame 4 is beyond sequence 0's 3 frames"):
        load_eval_set(root, det, [0])


def test_sequences_default_and_missing(tmp_path):
    root, det = _tracking_root(tmp_path, [CAR_LABEL], [TP_DET])
    assert evaluate_kitti_ap(root, det).n_images == 1  # sequences with detections by default
    with pytest.raises(FileNotFoundError, match=r"detection file not found for sequence 3"):
        (root / "label_02" / "0003.txt").write_text(CAR_LABEL + "\n")
        load_eval_set(root, det, [0, 3])


# ---------------------------------------------------------------------------------------------------
# errors


def test_bad_lines_name_file_and_line(tmp_path):
    gt_dir, det_dir = _perfect_image_dirs(tmp_path, 3)
    (det_dir / "000001.txt").write_text(
        "Car -1 -1 0 1 2 3 4 1 1 1 0 0 0 0 0.5\nCar -1 -1 0 1 2 3 4 1 1 1 0 0 0 0\n"
    )
    with pytest.raises(KittiFormatError, match=r"000001\.txt:2: expected 16 fields"):
        load_eval_set(gt_dir, det_dir)
    (det_dir / "000001.txt").write_text("Car -1 -1 0 1 2 3 x 1 1 1 0 0 0 0 0.5\n")
    with pytest.raises(KittiFormatError, match=r"000001\.txt:1: non-numeric"):
        load_eval_set(gt_dir, det_dir)


def test_layout_mismatch_and_extra_files(tmp_path):
    gt_dir, det_dir = _perfect_image_dirs(tmp_path, 2)
    with pytest.raises(ValueError, match="does not hold tracking result files"):
        load_eval_set(KITTI, det_dir, [6])
    with pytest.raises(ValueError, match="does not hold object-format detections"):
        load_eval_set(gt_dir, POINTRCNN)
    with pytest.raises(ValueError, match="sequences only apply"):
        load_eval_set(gt_dir, det_dir, [0])
    (det_dir / "000007.txt").write_text("")
    with pytest.raises(ValueError, match=r"images without ground truth.*000007\.txt"):
        load_eval_set(gt_dir, det_dir)


def test_missing_detection_file_is_an_empty_image(tmp_path):
    gt_dir, det_dir = _perfect_image_dirs(tmp_path, 40)
    (det_dir / "000000.txt").unlink()
    res = evaluate(load_object_dirs(gt_dir, det_dir))
    # 39 of 40 found, scores 1…39: the recall stops at 39/40, precision 1 at 39 thresholds
    assert res.n_gt == (40, 40, 40)
    assert res.ap("R40")["3d@0.7"] == pytest.approx([100 * 38 / 40] * 3)


# ---------------------------------------------------------------------------------------------------
# CLI


def test_cli_writes_reference_layout(tmp_path, capsys):
    from train.ap_cli import add_ap_parser

    parser = argparse.ArgumentParser(prog="kalpose")
    add_ap_parser(parser.add_subparsers(dest="command"))
    ref = _reference()["tiny"]
    out = tmp_path / "ap.json"
    ns = parser.parse_args(
        [
            "ap",
            "--gt",
            str(AP_REF / ref["gt"]),
            "--detections",
            str(AP_REF / ref["detections"]),
            "--json",
            str(out),
        ]
    )
    assert ns.func(ns) == 0
    got = json.loads(out.read_text())
    assert list(got) == ["R40", "R11"]
    assert list(got["R40"]) == list(ref["R40"]) and list(got["R11"]) == list(ref["R11"])
    assert _worst_diff(got, ref) < TOL
    table = capsys.readouterr().out
    assert "AP_3D @0.7" in table and "R40 E" in table and "8.33" in table  # tiny 2d@0.7 R40 easy


def test_cli_split_selects_sequences(tmp_path, capsys):
    from train.ap_cli import add_ap_parser

    parser = argparse.ArgumentParser(prog="kalpose")
    add_ap_parser(parser.add_subparsers(dest="command"))
    ns = parser.parse_args(["ap", "--gt", str(KITTI), "--detections", str(POINTRCNN), "--split", "subval"])
    with pytest.raises(FileNotFoundError, match="detection file not found for sequence 1"):
        ns.func(ns)  # the PointRCNN files deliberately hold only subtrain sequences


# ---------------------------------------------------------------------------------------------------
# speed: all 21 KITTI tracking sequences


def _noisy_label_detections(out: Path, rng) -> None:
    """Detections made from label_02: every non-DontCare object, noise on 2D and 3D, random scores."""
    out.mkdir()
    for f in sorted((KITTI / "label_02").glob("*.txt")):
        lines = []
        for line in f.read_text().splitlines():
            p = line.split()
            if p[2] == "DontCare" or rng.random() < 0.1:
                continue
            v = np.array([float(x) for x in p[6:17]])
            v[:4] += rng.normal(0, 3, 4)
            v[7:10] += rng.normal(0, 0.3, 3) * [1, 0.2, 1]
            # the label's truncation level is kept: an object beside the camera (z <= 0) is only
            # legal in a result file that marks it truncated (kalpose_env.kitti's depth rule)
            lines.append(
                f"{p[0]} -1 {p[2]} {p[3]} -1 0 " + " ".join(f"{x:.4f}" for x in v) + f" {rng.normal():.4f}"
            )
        (out / f.name).write_text("\n".join(lines) + "\n")


@pytest.mark.slow
def test_all_21_sequences_under_a_minute(tmp_path):
    det = tmp_path / "det"
    _noisy_label_detections(det, np.random.default_rng(0))
    t0 = time.perf_counter()
    res = evaluate_kitti_ap(KITTI, det, list(range(21)))
    elapsed = time.perf_counter() - t0
    assert res.n_images == 8008
    assert elapsed < 60, f"21 sequences took {elapsed:.1f} s"
    assert 30 < res.ap("R40")["2d@0.5"][0] <= 100
