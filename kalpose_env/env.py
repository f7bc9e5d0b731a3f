"""``KalPose-v0``: one window of noisy vehicle detections per episode, scored against ground truth.

Why this file is long: :class:`KalPoseEnv`'s docstring is the environment's whole documentation in
Gymnasium's layout (description, action and observation spaces, rewards, starting state, episode
end, vector envs, arguments: about 165 lines), and its constructor checks every keyword before any
work; the two wrappers (:class:`BidirectionalEpisodes`, :class:`StepTrace`) are short and are kept
with the env they wrap. Splitting the class would move its documentation away from the code it
documents.
"""

from __future__ import annotations

import math
import operator
from typing import Any, Final, SupportsFloat

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium import spaces

from kalpose_env.checks import check_bool, check_instance, check_int, check_name, check_optional_name
from kalpose_env.cob import CobFn, empirical_cob
from kalpose_env.geometry import POSE_DIM, POSE_FIELDS, YAW, X, Y, Z
from kalpose_env.metrics import REWARDS, check_reward, frame_reward, iou3d_hit, summarize
from kalpose_env.render import EpisodeView, ansi_row, birdseye
from kalpose_env.window_options import check_options
from kalpose_env.windows import WindowsDataset, build_windows

DIRECTIONS: Final[tuple[str, ...]] = ("forward", "backward")
CONTEXTS: Final[tuple[str, ...]] = ("window", "causal")
SAMPLINGS: Final[tuple[str, ...]] = ("sequential", "random")
#: The keys ``reset(options=...)`` understands.
RESET_OPTIONS: Final[tuple[str, ...]] = ("index", "direction")
#: Bound of the pose boxes (metres / radians): wide enough for any detection, finite for samplers.
POSE_BOUND: Final[float] = 1000.0
#: Bound of the ego-pose boxes (``ego_pose=True``): rotation entries and translations in metres.
EGO_BOUND: Final[float] = 1.0e5

ObsType = dict[str, npt.NDArray[np.float32]]


class KalPoseEnv(gym.Env[ObsType, npt.NDArray[np.float32]]):
    """Filter a window of noisy 3D vehicle detections, one frame per step.

    ## Description

    KalPose turns the DeepKalPose task (Di Bella et al., Electronics Letters 2024) into an
    episodic environment. A vehicle track is cut into windows of ``T`` frames (10 Hz, KITTI
    camera-2 frame: x right, y down, z forward, metres; yaw = KITTI ``rotation_y``). Each episode
    streams one window: at step ``k`` the agent sees the detector's measurement of frame ``k``
    (and, depending on ``context``, the rest of the window) and answers with its estimate of the
    true pose ``[x, y, z, yaw]`` of that frame. Windows come from one
    :class:`~kalpose_env.windows.WindowsDataset`, the same arrays the batched trainer and the
    evaluation read.

    ## Action Space

    ``Box(-1000, 1000, (4,), float32)``: the estimate ``[x, y, z, yaw]`` of the current frame
    (metres, radians; yaw is compared after wrapping). Finite values outside the box are clipped
    to it (so the reward stays finite); a shape other than ``(4,)`` (a (2, 2) or (1, 4) array is
    not reshaped), a non-real dtype (complex, bool, object) or a non-finite value raises
    ``ValueError``.

    ## Observation Space

    A ``Dict`` of float32 arrays, always finite (a missed detection is 0 with ``detected = 0``,
    never NaN):

    | Key           | Shape  | Meaning                                                          |
    |---------------|--------|------------------------------------------------------------------|
    | `measurement` | (4,)   | detected pose of the current frame, 0 if missed                  |
    | `detected`    | (1,)   | 1 if the detector saw the car in the current frame               |
    | `window`      | (T, 4) | the window's measurements in stream order (0 where not visible)  |
    | `window_mask` | (T,)   | 1 where `window` holds a visible detection                       |
    | `step`        | (1,)   | index k of the current frame in the stream, 0 … T-1              |
    | `direction`   | (1,)   | stream direction of the episode: 0 forward, 1 backward           |

    With ``ego_pose=True`` two more keys carry the camera's pose in the sequence's world frame
    (``WindowsDataset.T_world_cam``; what a world-frame agent needs, :mod:`agents.frame`):

    | Key                  | Shape     | Meaning                                                |
    |----------------------|-----------|--------------------------------------------------------|
    | `T_world_cam`        | (4, 4)    | camera pose at the current frame                       |
    | `window_T_world_cam` | (T, 4, 4) | camera pose at each frame of `window` (identity where  |
    |                      |           | not yet revealed)                                      |

    With ``context="window"`` (the paper's offline smoother) the whole window is visible at every
    step; with ``context="causal"`` (online) entries after step ``k`` are masked out.
    With ``direction="backward"`` the window is streamed reversed (the paper's S^b); the
    ``direction`` entry says which, so an agent trained for one direction (``edlkf-backward``) can
    refuse the other and DeepKalPose can pick its branch from the observation alone (SB3's
    ``evaluate_policy`` hands a policy nothing else).

    ## Rewards

    Chosen by ``reward=`` (:func:`kalpose_env.metrics.frame_reward`), always of the action against
    the ground truth of the frame it estimates, on every frame (detected or not):

    * ``"paper"`` (default): ``-(|Δx| + |Δy| + |Δz| + 1 - cos Δyaw)``, the paper's training loss, so
      the return is minus the summed supervised loss of the episode.
    * ``"iou3d"``: 1 if the estimated box — the action's pose with the frame's ground-truth size
      ``dims`` — has 3D IoU > 0.7 with the ground-truth box (the KITTI AP_3D@0.7 criterion), else 0.
    * ``"acc"``: 1 if the yaw error is < π/18 *and* the relative translation error
      ``||t̂ − t|| / ||t||`` is < 5 % (:data:`~kalpose_env.metrics.ACC_TRANSLATION_THRESHOLD`), else 0.

    The two hit-or-miss rewards have no gradient in the action: they are what supervised training
    cannot optimise directly, and what RL can. Their episode return is the number of hit frames;
    the final ``info["episode_metrics"]`` carries their rates (``iou3d_hit_pct``, ``acc_hit_pct``).

    ## Starting State

    ``reset`` selects a window of the env's *shard*: with ``sampling="sequential"`` the windows of
    the shard are visited in order (wrapping), with ``sampling="random"`` one is drawn with
    ``self.np_random`` (seeded by ``reset(seed=...)``: different seeds, different episodes).

    **Seeds choose the start in sequential mode too.** ``reset(seed=s)`` restarts the sequential
    order at position ``(s // n) % size`` of the env's shard (``n = shards``, ``size`` its number
    of windows); with the default ``shards=1`` that is window ``s % N``. So the same seed gives the
    same episodes, and a loop ``for s in range(k): env.reset(seed=s)`` scores k different windows
    (not window 0 k times); an unseeded reset continues from where the last one left off. A seed
    must be an integer >= 0.

    Shards (for vector envs): ``shards=n`` cuts the N windows into n interleaved shards, shard j
    holding windows j, j + n, j + 2n, …; an env's shard is ``seed % n`` of its last seeded reset,
    and a seeded reset starts the shard at position ``(seed // n) % size`` (above): seeds
    0 … n − 1 start every shard at its first window. Gymnasium's vector envs
    (``gym.make_vec(..., shards=n)`` then ``reset(seed=s)``) and SB3's
    ``make_vec_env(..., n_envs=n, seed=s, env_kwargs={"shards": n})`` seed sub-env i with s + i,
    so the n sub-envs get the n different shards: together they cover each window exactly once
    per pass. In sequential mode ``info["lap"]`` (reset and step infos) counts the env's complete
    passes over its shard before this episode, so the episodes with ``lap == 0`` of the n
    sub-envs are every window exactly once (⌈N/n⌉ episodes per env hold them; an env whose shard
    is one window shorter starts lap 1 in the last of them). With ``shards > 1`` the first
    reset must be seeded (otherwise the env cannot know its shard: ``ValueError``). The default
    ``shards=1`` is the whole dataset, and ``reset(seed=s)`` starts at window ``s % N``; without
    shards, the sub-envs of a vector env (seeds s, s + 1, …) start at neighbouring windows and
    overlap.

    ``options={"index": i, "direction": "forward"|"backward"}`` picks a window (any of the
    dataset, an integer) and a direction; other option keys raise ``ValueError``.

    ## Episode End

    * Termination: all ``T`` frames of the window have been estimated. The final ``info``
      carries ``episode_metrics`` (ARED, Acc, Mederr, MSE under both protocols) and
      ``estimates`` (T, 4) in forward time.
    * Truncation: never (the episode length is fixed at ``T``).

    ``info`` of every step describes the frame the action estimated: ``gt`` (4,), ``depth``,
    ``occlusion``, ``truncation``, ``detected``, ``frame`` (index in forward time), ``index``
    (window), ``direction``, ``ids`` (source, sequence, track, first frame) and, in sequential
    mode, ``lap`` (see Starting State).

    **``info["gt"]`` is the ground truth, there for scoring and debugging: a policy must never
    see it** (nor ``depth``, the true depth, ``episode_metrics`` or ``estimates``, which are scored
    against it). The observation holds only what a filter may know. SB3's ``predict`` /
    ``evaluate_policy`` and torchrl's collectors hand a policy the observation alone; a hand-written
    loop must not pass ``info`` to it (or train on ``info["gt"]`` as an input).

    ## Vector envs and autoreset

    Gymnasium 1.x vector envs reset a finished sub-env in one of two ways
    (``gym.make_vec(..., vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP})``):

    * ``NEXT_STEP`` (the default): the step that ends an episode returns its last observation;
      the *next* ``step`` ignores its action, resets the sub-env and returns the new episode's
      first observation (``step == 0``) with reward 0.
    * ``SAME_STEP``: the step that ends an episode already returns the new episode's first
      observation (the last one is in ``info["final_obs"]``).

    A recurrent policy must therefore restart at ``step == 0`` rather than count steps or wait
    for SB3's ``episode_start``: every KalPose agent does, so both modes give the returns of a
    single env (SB3's own ``VecEnv`` behaves like ``SAME_STEP``). See Starting State for
    ``shards=n``, which gives the n sub-envs n different windows.

    ## Arguments

    ```python
    import gymnasium as gym
    import kalpose_env  # registers KalPose-v0

    env = gym.make("KalPose-v0", source="synthetic", detector="mono", window=20,
                   split="subtrain", direction="forward", context="window",
                   sampling="sequential", render_mode=None)
    ```

    * ``source``: ``synthetic`` (default, embedded), ``linear-gaussian`` or ``kitti``.
    * ``detector``: ``mono`` (default), ``gaussian`` or ``file`` (with ``detections=DIR``).
    * ``window``, ``stride``, ``split`` (``subtrain``, ``subval``, ``all``), ``data_seed``:
      passed to :func:`~kalpose_env.windows.build_windows` together with any extra keyword
      (``kitti_root``, ``sequences``, ``detections``, ``score_threshold``, ...).
    * ``dataset``: a ready :class:`~kalpose_env.windows.WindowsDataset` (instead of the above:
      with it, a non-default ``source``, ``window``, ``split``, ... would have no effect and raises
      ``ValueError``).
    * ``direction``, ``context``, ``sampling``, ``shards``: see above. ``render_mode``: ``ansi``
      or ``rgb_array``. ``ego_pose``: add the ego-pose keys to the observation (default off).
    * ``reward``: ``paper`` (default), ``iou3d`` or ``acc`` (see Rewards).
    * Any other keyword raises ``TypeError`` naming it (a typo such as ``spilt=`` must not
      silently give the default split).
    * Every keyword is checked by :mod:`kalpose_env.checks` before any work: ``window=True``,
      ``data_seed=1.9``, ``window="20"`` or ``ego_pose="no"`` raise ``TypeError``, a NaN or a
      value out of range ``ValueError``, each naming the keyword.

    ## Version History

    * v0: initial release.
    """

    metadata: dict[str, Any] = {"render_modes": ["ansi", "rgb_array"], "render_fps": 10}  # noqa: RUF012

    def __init__(
        self,
        source: str = "synthetic",
        detector: str | None = None,
        window: int = 20,
        stride: int = 1,
        split: str = "subtrain",
        data_seed: int = 0,
        direction: str = "forward",
        context: str = "window",
        sampling: str = "sequential",
        render_mode: str | None = None,
        dataset: WindowsDataset | None = None,
        shards: int = 1,
        ego_pose: bool = False,
        reward: str = "paper",
        **options: Any,
    ) -> None:
        check_options(options, "KalPoseEnv()")
        self.reward = check_reward(check_name("reward", reward, REWARDS))
        direction = check_name("direction", direction, DIRECTIONS)
        context = check_name("context", context, CONTEXTS)
        sampling = check_name("sampling", sampling, SAMPLINGS)
        render_mode = check_optional_name("render_mode", render_mode, self.metadata["render_modes"])
        shards = check_int("shards", shards, low=1)
        ego_pose = check_bool("ego_pose", ego_pose)
        # build_windows calls it ``seed``: checked here so that the message names this keyword
        data_seed = check_int("data_seed", data_seed, low=0)
        if dataset is not None:
            check_instance("dataset", dataset, WindowsDataset)
            _refuse_ignored_build_args(source, detector, window, stride, split, data_seed, options)
            self.dataset = dataset
        else:
            self.dataset = build_windows(source, detector, window, stride, split, data_seed, **options)
        self.direction = direction
        self.context = context
        self.sampling = sampling
        self.render_mode = render_mode
        if shards > self.dataset.n_windows:
            raise ValueError(f"shards={shards} is more than the {self.dataset.n_windows} windows")
        self.shards = int(shards)
        t = self.dataset.window
        self.T = t
        bound = np.float32(POSE_BOUND)
        self.observation_space: spaces.Dict = spaces.Dict(  # type: ignore[assignment]
            {
                "measurement": spaces.Box(-bound, bound, (POSE_DIM,), np.float32),
                "detected": spaces.Box(0.0, 1.0, (1,), np.float32),
                "window": spaces.Box(-bound, bound, (t, POSE_DIM), np.float32),
                "window_mask": spaces.Box(0.0, 1.0, (t,), np.float32),
                "step": spaces.Box(0.0, float(t - 1), (1,), np.float32),
                "direction": spaces.Box(0.0, 1.0, (1,), np.float32),
            }
        )
        self.ego_pose = bool(ego_pose)
        if self.ego_pose:
            eb = np.float32(EGO_BOUND)
            self.observation_space.spaces["T_world_cam"] = spaces.Box(-eb, eb, (4, 4), np.float32)
            self.observation_space.spaces["window_T_world_cam"] = spaces.Box(-eb, eb, (t, 4, 4), np.float32)
        self.action_space = spaces.Box(-bound, bound, (POSE_DIM,), np.float32)
        # Episode state (set by reset). The shard is known after a seeded reset (or when unsharded).
        self._shard: int | None = 0 if self.shards == 1 else None
        self._next_index = 0
        self._start = 0
        self._index = -1
        self._ep_direction = direction
        self._lap: int | None = None
        self._k = 0
        self._meas = np.zeros((t, POSE_DIM), np.float32)
        self._det = np.zeros(t, np.float32)
        self._gt = np.zeros((t, POSE_DIM), np.float64)
        self._win = np.zeros((t, POSE_DIM), np.float32)
        self._mask = np.zeros(t, np.float32)
        self._est = np.zeros((t, POSE_DIM), np.float64)
        self._order = np.arange(t)
        self._dims = np.zeros((t, 3), np.float64)
        self._ego = np.tile(np.eye(4, dtype=np.float32), (t, 1, 1))
        self._win_ego = self._ego.copy()

    # ------------------------------------------------------------------ episode control
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsType, dict[str, Any]]:
        if seed is not None:
            seed = check_int("seed", seed, low=0)
        if options is not None and not isinstance(options, dict):
            raise TypeError(f"options must be a dict or None, got {type(options).__name__}")
        super().reset(seed=seed)
        options = options or {}
        for key in options:
            if key not in RESET_OPTIONS:
                raise ValueError(f"unknown reset option {key!r}; valid: {', '.join(RESET_OPTIONS)}")
        if seed is not None:
            self._shard = seed % self.shards
            # A seeded reset restarts the sequential order at a position chosen by the seed (the
            # docstring's Starting State): the same seed, the same episodes; another seed, another start.
            size = len(range(self._shard, self.dataset.n_windows, self.shards))
            self._start = (seed // self.shards) % size
            self._next_index = 0
        n = self.dataset.n_windows
        lap: int | None = None
        if "index" in options:
            index = _window_index(options["index"], n)
        else:
            if self._shard is None:
                raise ValueError(
                    f"shards={self.shards}: the first reset must be seeded (the env's shard is seed % "
                    "shards; gymnasium's vector reset(seed=s) and SB3's make_vec_env(seed=s) seed "
                    "sub-env i with s + i)"
                )
            size = len(range(self._shard, n, self.shards))
            if self.sampling == "random":
                pos = int(self.np_random.integers(size))
            else:
                pos, lap = (self._start + self._next_index) % size, self._next_index // size
                self._next_index += 1
            index = self._shard + pos * self.shards
        direction = str(options.get("direction", self.direction))
        if direction not in DIRECTIONS:
            raise ValueError(f"unknown direction {direction!r}; valid: {', '.join(DIRECTIONS)}")
        self._index, self._ep_direction, self._k, self._lap = index, direction, 0, lap
        t = self.T
        self._order = np.arange(t) if direction == "forward" else np.arange(t - 1, -1, -1)
        ds = self.dataset
        self._meas = ds.meas[index][self._order].astype(np.float32)
        self._det = ds.detected[index][self._order].astype(np.float32)
        self._meas[self._det == 0] = 0.0
        self._gt = np.asarray(ds.gt[index][self._order], dtype=np.float64)
        self._dims = np.asarray(ds.dims[index][self._order], dtype=np.float64)
        self._est = np.zeros((t, POSE_DIM), np.float64)
        self._ego = ds.T_world_cam[index][self._order].astype(np.float32)
        if self.context == "window":
            self._win = self._meas.copy()
            self._mask = self._det.copy()
            self._win_ego = self._ego.copy()
        else:
            self._win = np.zeros((t, POSE_DIM), np.float32)
            self._mask = np.zeros(t, np.float32)
            self._win_ego = np.tile(np.eye(4, dtype=np.float32), (t, 1, 1))
            self._reveal(0)
        info: dict[str, Any] = {"index": index, "direction": direction, "ids": ds.ids(index)}
        if lap is not None:
            info["lap"] = lap
        return self._obs(), info

    def _reveal(self, k: int) -> None:
        self._win[k] = self._meas[k]
        self._mask[k] = self._det[k]
        self._win_ego[k] = self._ego[k]

    def _obs(self) -> ObsType:
        k = min(self._k, self.T - 1)
        obs = {
            "measurement": self._meas[k].copy(),
            "detected": self._det[k : k + 1].copy(),
            "window": self._win.copy(),
            "window_mask": self._mask.copy(),
            "step": np.array([k], dtype=np.float32),
            "direction": np.array([float(self._ep_direction == "backward")], dtype=np.float32),
        }
        if self.ego_pose:
            obs["T_world_cam"] = self._ego[k].copy()
            obs["window_T_world_cam"] = self._win_ego.copy()
        return obs

    def step(self, action: npt.ArrayLike) -> tuple[ObsType, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._index < 0:
            raise RuntimeError("call reset() before step()")
        if self._k >= self.T:
            raise RuntimeError("the episode has terminated; call reset()")
        given = np.asarray(action)
        if given.shape != (POSE_DIM,):
            raise ValueError(f"action must have shape ({POSE_DIM},) = {list(POSE_FIELDS)}, got {given.shape}")
        if given.dtype.kind not in "iuf":
            raise ValueError(f"action must be real numbers (float or int), got dtype {given.dtype}")
        a = given.astype(np.float64)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        a = np.clip(a, -POSE_BOUND, POSE_BOUND)
        k = self._k
        g = self._gt[k]
        if self.reward == "paper":
            reward = -(
                abs(a[X] - g[X]) + abs(a[Y] - g[Y]) + abs(a[Z] - g[Z]) + 1.0 - math.cos(a[YAW] - g[YAW])
            )
        else:
            reward = float(frame_reward(self.reward, a[None], g[None], self._dims[k : k + 1])[0])
        self._est[k] = a
        frame = int(self._order[k])
        ds = self.dataset
        i = self._index
        info: dict[str, Any] = {
            "gt": g.copy(),
            "depth": float(ds.depth[i, frame]),
            "occlusion": int(ds.occlusion[i, frame]),
            "truncation": float(ds.truncation[i, frame]),
            "detected": bool(self._det[k] > 0),
            "frame": frame,
            "index": i,
            "direction": self._ep_direction,
            "ids": ds.ids(i),
        }
        if self._lap is not None:
            info["lap"] = self._lap
        self._k = k + 1
        terminated = self._k >= self.T
        if terminated:
            est_fwd = self.estimates()
            info["estimates"] = est_fwd
            hits = iou3d_hit(est_fwd, ds.gt[i], ds.dims[i])  # once for both protocols
            info["episode_metrics"] = {
                "detected": summarize(est_fwd, ds.gt[i], ds.detected[i], iou_hits=hits),
                "all": summarize(est_fwd, ds.gt[i], iou_hits=hits),
            }
        elif self.context == "causal":
            self._reveal(self._k)
        return self._obs(), float(reward), terminated, False, info

    def estimates(self) -> npt.NDArray[np.float64]:
        """The actions of the current episode so far, (T, 4) in forward time (0 where not yet)."""
        out = np.zeros_like(self._est)
        out[self._order] = self._est
        return out

    # ------------------------------------------------------------------ rendering
    def render(self) -> str | npt.NDArray[np.uint8] | None:  # type: ignore[override]
        """The last step as an ANSI text row (``ansi``) or the episode so far as a bird's-eye view
        (``rgb_array``); the renderer is handed a copy of what it draws (:class:`EpisodeView`)."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode=...")
            return None
        view = EpisodeView(
            gt=self._gt.copy(),
            meas=self._meas.copy(),
            detected=self._det > 0,
            estimates=self._est.copy(),
            steps=self._k,
        )
        if self.render_mode == "ansi":
            return ansi_row(view)
        return birdseye(view)


#: The dataset-building arguments of :class:`KalPoseEnv` and their defaults: with ``dataset=`` any
#: other value of them would be ignored, so it is refused.
_BUILD_DEFAULTS: Final[dict[str, Any]] = {
    "source": "synthetic",
    "detector": None,
    "window": 20,
    "stride": 1,
    "split": "subtrain",
    "data_seed": 0,
}


def _refuse_ignored_build_args(
    source: Any, detector: Any, window: Any, stride: Any, split: Any, data_seed: Any, options: dict[str, Any]
) -> None:
    """With ``dataset=`` the windows are already cut: a non-default build argument (``window=10``,
    ``split="subval"``, ``sequences=[1]``) would silently do nothing, so it is a ``ValueError``."""
    given = {"source": source, "detector": detector, "window": window, "stride": stride}
    given.update({"split": split, "data_seed": data_seed})
    defaults = _BUILD_DEFAULTS
    ignored = [k for k, v in given.items() if type(v) is not type(defaults[k]) or v != defaults[k]]
    ignored += list(options)
    if ignored:
        raise ValueError(
            f"KalPoseEnv(dataset=...) uses the dataset's own windows: {', '.join(ignored)} would have no "
            "effect; drop them (or build the dataset with them: kalpose_env.windows.build_windows)"
        )


def _window_index(value: Any, n: int) -> int:
    """``options["index"]`` as a window index in [0, n): an integer (2.7 or True is refused)."""
    if isinstance(value, bool | np.bool_):
        raise ValueError(f"options['index'] must be an integer, got {value!r}")
    try:
        index = operator.index(value)
    except TypeError:
        raise ValueError(f"options['index'] must be an integer, got {value!r}") from None
    if not 0 <= index < n:
        raise ValueError(f"options['index'] must be in [0, {n}), got {index}")
    return index


class BidirectionalEpisodes(gym.Wrapper[ObsType, npt.NDArray[np.float32], ObsType, npt.NDArray[np.float32]]):
    """Run the forward and then the backward episode of each window and combine them with a COB.

    Episodes alternate: ``reset()`` starts the forward episode of a window, the next ``reset()``
    the backward episode of the *same* window. When the backward episode terminates, ``info``
    holds ``combined`` (T, 4) in forward time, ``cob_choice`` (the weight of the backward
    branch), ``forward`` and ``backward`` estimates and ``combined_metrics`` under both
    protocols. The COB is pluggable (default: the paper's empirical rule,
    :func:`kalpose_env.cob.empirical_cob`). Each branch is its own episode, so recurrent
    policies see ``episode_start`` at the start of each branch.
    """

    def __init__(self, env: gym.Env[ObsType, npt.NDArray[np.float32]], cob: CobFn = empirical_cob) -> None:
        super().__init__(env)
        self.cob = cob
        self._pending: tuple[int, npt.NDArray[np.float64]] | None = None
        self._phase = "forward"

    @property
    def base(self) -> KalPoseEnv:
        env = self.env.unwrapped
        assert isinstance(env, KalPoseEnv)
        return env

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsType, dict[str, Any]]:
        opts = dict(options or {})
        if self._phase == "backward" and self._pending is not None and "index" not in opts:
            opts["index"] = self._pending[0]
            opts["direction"] = "backward"
        else:
            opts["direction"] = "forward"
            self._phase = "forward"
            self._pending = None
        obs, info = self.env.reset(seed=seed, options=opts)
        info["branch"] = opts["direction"]
        return obs, info

    def step(
        self, action: npt.NDArray[np.float32]
    ) -> tuple[ObsType, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated:
            if info["direction"] == "forward":
                self._pending = (int(info["index"]), np.asarray(info["estimates"]))
                self._phase = "backward"
            elif self._pending is not None and self._pending[0] == info["index"]:
                ds = self.base.dataset
                i = int(info["index"])
                fwd, bwd = self._pending[1][None], np.asarray(info["estimates"])[None]
                combined, choice = self.cob(fwd, bwd, ds.meas[i : i + 1], ds.detected[i : i + 1])
                info["forward"], info["backward"] = fwd[0], bwd[0]
                info["combined"], info["cob_choice"] = combined[0], float(choice[0])
                info["combined_metrics"] = {
                    "detected": summarize(combined[0], ds.gt[i], ds.detected[i]),
                    "all": summarize(combined[0], ds.gt[i]),
                }
                self._pending = None
                self._phase = "forward"
        return obs, reward, terminated, truncated, info


class StepTrace(gym.Wrapper[ObsType, npt.NDArray[np.float32], ObsType, npt.NDArray[np.float32]]):
    """Put an agent's per-step internals into ``info["trace"]`` while stepping (for debugging).

    ``agent`` is any object with ``trace_arrays(meas (1, T, 4), detected (1, T)) -> dict`` (every
    KalPose agent has it). After each step, ``info["trace"]`` holds the row of the current step:
    ``measurement``, ``detected``, ``posterior`` and what the agent has of ``prior``,
    ``innovation``, ``gain``, ``covariance``, plus ``gt`` and ``error`` (posterior − gt, yaw wrapped)
    — computed from the part of the window the observation shows, exactly what the agent's own
    step saw. Costs one batched pass per step: a debugging tool, not for training.
    """

    def __init__(self, env: gym.Env[ObsType, npt.NDArray[np.float32]], agent: Any) -> None:
        super().__init__(env)
        self.agent = agent
        self._obs: ObsType | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsType, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        return obs, info

    def step(
        self, action: npt.NDArray[np.float32]
    ) -> tuple[ObsType, SupportsFloat, bool, bool, dict[str, Any]]:
        from kalpose_env.metrics import pose_errors

        assert self._obs is not None, "call reset() first"
        seen = self._obs
        obs, reward, terminated, truncated, info = self.env.step(action)
        k = int(seen["step"][0])
        mask = seen["window_mask"][None] > 0.5
        window = np.where(mask[..., None], seen["window"][None].astype(np.float64), 0.0)
        tr = self.agent.trace_arrays(window, mask)
        row = {key: np.asarray(v)[0, k] for key, v in tr.items()}
        row["gt"] = info["gt"]
        row["error"] = pose_errors(row["posterior"], info["gt"])
        info["trace"] = row
        self._obs = obs
        return obs, reward, terminated, truncated, info
