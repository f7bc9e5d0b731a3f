"""Synthetic driving scenes: an ego camera in traffic, seen like KITTI tracking sees it.

This is the ``synthetic`` source of the windows dataset. Each of the 21 scenes mirrors one KITTI
tracking sequence: a 10 Hz video (:data:`~kalpose_env.geometry.DT`) of 150–800 frames from a camera
on a car driving through city, residential, arterial or country-road traffic. Every car that the
camera sees becomes a :class:`~kalpose_env.tracks.Track` of ground-truth poses in the KITTI
rectified camera-2 frame (x right, y down, z forward, metres; yaw = ``rotation_y``)::

    tracks = synthetic_tracks(range(21), seed=0)             # every scene, default knobs
    tracks = synthetic_tracks([3], seed=0, layout="city")    # any SceneConfig field overrides

Where each part lives (lower modules never import higher ones)
--------------------------------------------------------------
=================== =========================================================================
``config``          :class:`SceneConfig` (the knobs), street :data:`LAYOUTS`, vehicle kind codes
``road``            centre line from a curvature profile, intersections and lights, ground elevation
``state``           struct-of-arrays vehicle slots, the path bank, entries, stop lines, the record
``scene``           one sequence's set-up: cross streets, entries, ego plan, spawning, turns, parked cars
``traffic``         the lock-step simulation of all scenes: IDM, lights, lane changes, spawn/despawn
``camera``          world → camera, box projection, truncation, occluded fraction and level
``observe``         a scene's vehicles as the ego camera sees them → tracks with metadata
``generate``        :func:`synthetic_tracks` (the entry point) and :func:`scene_stats`
=================== =========================================================================

Randomness: sequence ``k`` uses ``default_rng(SeedSequence([seed, 5003, k]))`` only, so a scene
is the same whatever other scenes are built with it. All scenes of one call are simulated in
lock-step (one numpy operation per frame for every car of every scene): the 21 scenes take
about 2.5 s on one (slow) core.
"""

from kalpose_env.scenes.camera import occluded_fraction, occlusion_level, project_boxes
from kalpose_env.scenes.config import (
    KIND_CROSSING,
    KIND_NAMES,
    KIND_ONCOMING,
    KIND_PARKED,
    KIND_SAME,
    KIND_TURNING,
    LAYOUTS,
    SEED_TAG,
    Layout,
    SceneConfig,
)
from kalpose_env.scenes.generate import scene_stats, synthetic_tracks

__all__ = [
    "KIND_CROSSING",
    "KIND_NAMES",
    "KIND_ONCOMING",
    "KIND_PARKED",
    "KIND_SAME",
    "KIND_TURNING",
    "LAYOUTS",
    "SEED_TAG",
    "Layout",
    "SceneConfig",
    "occluded_fraction",
    "occlusion_level",
    "project_boxes",
    "scene_stats",
    "synthetic_tracks",
]
