"""The entry points of the synthetic scenes: :func:`synthetic_tracks` builds them, :func:`scene_stats`
summarises the tracks.

:func:`synthetic_tracks` draws each requested scene (length, layout: :func:`make_scene`), sets
them all up, runs the lock-step traffic simulation once for all of them and observes each scene
with its ego camera. Sequence ``k`` uses ``default_rng(SeedSequence([seed, SEED_TAG, k]))`` only
(:data:`~kalpose_env.scenes.config.SEED_TAG` = 5003), so a scene is the same whatever other
scenes are built with it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import fields
from typing import Any

import numpy as np

from kalpose_env.geometry import Z
from kalpose_env.scenes.config import KIND_NAMES, LAYOUTS, SEED_TAG, SceneConfig
from kalpose_env.scenes.observe import observe
from kalpose_env.scenes.scene import Scene
from kalpose_env.scenes.traffic import World
from kalpose_env.tracks import Track


def make_scene(world: World, idx: int, sequence: int, seed: int, cfg: SceneConfig) -> Scene:
    """Draw scene ``sequence`` (its length, log-uniform in [min_frames, max_frames], and layout) and
    set it up as scene ``idx`` of ``world``."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), SEED_TAG, int(sequence)]))
    n_frames = round(float(np.exp(rng.uniform(np.log(cfg.min_frames), np.log(cfg.max_frames)))))
    if cfg.layout is not None:
        layout = LAYOUTS[cfg.layout][0]
    else:
        names = list(LAYOUTS)
        w = np.array([LAYOUTS[k][1] for k in names])
        layout = LAYOUTS[names[int(rng.choice(len(names), p=w / w.sum()))]][0]
    scene = Scene(world, idx, rng, layout, n_frames, cfg)
    scene.sequence = sequence
    world.scenes.append(scene)
    return scene


def synthetic_tracks(sequences: Sequence[int], seed: int, **kwargs: Any) -> list[Track]:
    """Ground-truth car tracks of the synthetic scenes ``sequences`` (see :mod:`kalpose_env.scenes`).

    Args:
        sequences: scene indices (0–20 mirror KITTI's 21 sequences; any non-negative int works).
        seed: master seed; scene ``k`` draws only from ``SeedSequence([seed, 5003, k])``.
        **kwargs: overrides of :class:`SceneConfig` fields (e.g. ``traffic_density=1.5``).

    Returns:
        Tracks ordered by sequence (as given), then track id and first frame. Frames are
        consecutive within a track; ``Track.extra`` carries per-frame metadata
        (:mod:`kalpose_env.scenes.observe`).
    """
    names = {f.name for f in fields(SceneConfig)}
    unknown = set(kwargs) - names
    if unknown:
        raise TypeError(f"unknown scene options {sorted(unknown)}; valid: {sorted(names)}")
    cfg = SceneConfig(**kwargs)
    if cfg.layout is not None and cfg.layout not in LAYOUTS:
        raise ValueError(f"unknown layout {cfg.layout!r}; valid: {', '.join(LAYOUTS)}")
    seqs = [int(k) for k in sequences]
    if not seqs:
        return []
    world = World(len(seqs))
    for n, k in enumerate(seqs):
        make_scene(world, n, k, int(seed), cfg)
    world.finalize()
    world.run()
    r = world.rec
    if r.t:
        rec = {k: np.concatenate(getattr(r, k)) for k in ("t", "car", "x", "y", "psi", "v", "lc")}
    else:
        rec = {k: np.zeros(0) for k in ("x", "y", "psi", "v", "lc")}
        rec["t"] = rec["car"] = np.zeros(0, dtype=np.int64)
    owner = world.cars.i["seq"][rec["car"]]
    order = np.argsort(owner, kind="stable")
    bounds = np.searchsorted(owner[order], np.arange(len(seqs) + 1))
    out: list[Track] = []
    for sc in world.scenes:
        sel = order[bounds[sc.idx] : bounds[sc.idx + 1]]
        out.extend(observe(sc, world, {k: a[sel] for k, a in rec.items()}))
    return out


def scene_stats(tracks: Sequence[Track]) -> dict[str, float]:
    """Summary statistics of a list of tracks (depth, track length, occlusion, truncation).

    Keys: ``tracks``, ``boxes``, ``depth_median``/``p90``/``max``, ``length_mean``/``median``/
    ``p10``/``p90``, ``occlusion_0`` … ``occlusion_3`` (fractions of boxes), ``truncated`` (share
    of boxes with truncation > 0) and ``kind_<name>`` (share of tracks of each kind, when known).
    """
    if not tracks:
        return {"tracks": 0.0, "boxes": 0.0}
    z = np.concatenate([tr.gt[:, Z] for tr in tracks])
    lengths = np.array([len(tr) for tr in tracks], dtype=np.float64)
    occ = np.concatenate([tr.occlusion for tr in tracks])
    trunc = np.concatenate([tr.truncation for tr in tracks])
    out = {
        "tracks": float(len(tracks)),
        "boxes": float(len(z)),
        "depth_median": float(np.median(z)),
        "depth_p90": float(np.percentile(z, 90)),
        "depth_max": float(z.max()),
        "length_mean": float(lengths.mean()),
        "length_median": float(np.median(lengths)),
        "length_p10": float(np.percentile(lengths, 10)),
        "length_p90": float(np.percentile(lengths, 90)),
        "truncated": float(np.mean(trunc > 0)),
    }
    for lvl in range(4):
        out[f"occlusion_{lvl}"] = float(np.mean(occ == lvl))
    if all("kind" in tr.extra for tr in tracks):
        kinds = np.array([tr.extra["kind"][0] for tr in tracks])
        for code, name in KIND_NAMES.items():
            out[f"kind_{name}"] = float(np.mean(kinds == code))
    return out
