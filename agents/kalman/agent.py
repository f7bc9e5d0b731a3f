"""Kalman-filter and RTS-smoother agents (registered names below), batched and step by step.

=================== =========================================================================
``kf-cv``           KF, constant velocity (state [x y z yaw vx vy vz]), generic noise
``kf-ca``           KF, constant acceleration (+ [ax ay az]), generic noise
``rts-cv``          RTS smoother, CV, generic noise
``kf-cv-tuned``     KF, CV, noise fitted on the scenario's subtrain split (stored, or fitted
                    on the fly from ``train=``); ``objective`` "paper-kf" (default) or "ml"
``rts-cv-tuned``    RTS, CV, fitted noise; ``objective`` "paper-rts" (default) or "ml"
``kf-true``         KF with the linear-gaussian source's true F, H, Q, R, m0, P0 (``model=``)
``rts-true``        RTS with the true model: with the KF, the exact MMSE estimators
=================== =========================================================================

Factory keyword arguments (all optional; :func:`agents.make_agent` refuses unknown ones): ``scenario`` (e.g.
``"linear-gaussian"``, ``"synthetic-mono"``), ``train`` (a training WindowsDataset), ``model``
(a LinearGaussianModel), ``noise`` (a :class:`KFNoise` or its dict), ``wrap_yaw``,
``heading_flip``, ``flip_mode``, ``depth_dependent``, ``yaw_order``, ``objective``,
``params_path``. Scenario defaults: linear-gaussian → no wrap, no flip correction, fixed R;
every real-detector scenario → wrap, AB3DMOT flip correction, depth-dependent R.

Frames before a track's first valid measurement (no estimate yet) output that first valid
measurement (batched: from the window; step by step: from the observation's ``window`` where
``window_mask``, so both agree whenever the env shows the whole window), and a window without
any valid measurement outputs ``H m0`` (kf-true) or zeros. The RTS agents instead give those
frames the smoother's backward prediction from the first valid frame.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np
import numpy.typing as npt

from agents.base import (
    OBS_DETECTED,
    OBS_MEASUREMENT,
    OBS_WINDOW,
    OBS_WINDOW_MASK,
    Agent,
    BoolArray,
    FloatArray,
    ObsDict,
    episode_starts,
    observation_steps,
    register_agent,
    require_observation_keys,
)
from agents.inputs import first_valid
from agents.kalman.axis_step import AxisState, AxisStepper
from agents.kalman.estimate import estimate_poses, pose_fallback
from agents.kalman.filter import FilterResult, kf_filter, spec_step
from agents.kalman.models import FIXED_NOISE, MONO_NOISE, KFNoise, spec_from_linear_gaussian
from agents.kalman.params import (
    PARAMS_PATH,
    FitSettings,
    default_settings,
    fit_cost,
    frame_key,
    load_tuned,
    read_params,
    spec_for,
)
from agents.kalman.peraxis import axis_blocks
from agents.kalman.smoother import SmoothResult, rts_smooth
from agents.kalman.spec import KFSpec, KFState
from kalpose_env.geometry import POSE_DIM
from kalpose_env.linear_gaussian import LinearGaussianModel
from kalpose_env.scenarios import SCENARIOS


class KalmanAgent(Agent):
    """A batched linear KF (``smoother=False``) or RTS smoother over a :class:`KFSpec`.

    ``estimate_arrays(meas (N, T, 4), detected (N, T)) -> (N, T, 4)`` filters all windows at
    once; :meth:`filter` / :meth:`smooth` give the full results (covariances, innovations,
    log-likelihoods). The KF overrides :meth:`predict` with a true one-step recursion carried
    in ``state`` (a :class:`KFState`); the smoother uses the base class's window-based predict.
    """

    name = "kf"

    def __init__(self, spec: KFSpec, *, smoother: bool = False) -> None:
        if spec.meas_dim != POSE_DIM:
            raise ValueError(f"the agent measures the pose ({POSE_DIM},), H has {spec.meas_dim} rows")
        self.spec = spec
        self.smoother = smoother
        #: What fitting the noise cost (:func:`agents.kalman.params.fit_cost`), None if not fitted.
        self.fit_cost: dict[str, Any] | None = None
        #: The spec to run in the world frame when its noise was fitted there (a tuned agent with
        #: a stored ``SCENARIO@world`` fit; :mod:`agents.frame`), and that fit's cost; None: ``spec``.
        self.world_spec: KFSpec | None = None
        self.world_fit_cost: dict[str, Any] | None = None

    def training_cost(self) -> dict[str, Any] | None:
        """Wall time and frames of the noise fit behind this filter (None: nothing was fitted)."""
        return self.fit_cost

    def filter(self, meas: FloatArray, detected: BoolArray) -> FilterResult:
        return kf_filter(meas, detected, self.spec)

    def smooth(self, meas: FloatArray, detected: BoolArray) -> SmoothResult:
        return rts_smooth(self.filter(meas, detected), self.spec)

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        return estimate_poses(self.spec, meas, detected, smoother=self.smoother)

    def trace_arrays(self, meas: FloatArray, detected: BoolArray) -> dict[str, npt.NDArray[Any]]:
        """Base trace plus ``prior`` H x⁻, ``innovation`` y, ``gain`` (pose block of
        K = P⁻ Hᵀ S⁻¹, 0 where no update), ``covariance`` (pose block of P; of the smoothed P
        for the RTS agent) and ``flipped`` (a heading flip was corrected)."""
        tr = super().trace_arrays(meas, detected)
        r = self.filter(meas, detected)
        H = self.spec.H
        P_prior = np.nan_to_num(r.P_prior)
        S = r.S
        HP = np.einsum("md,ntde->ntme", H, P_prior)  # H P⁻ (N,T,m,d)
        S_safe = np.where(r.updated[..., None, None], S, np.eye(S.shape[-1]))
        Kt = np.linalg.solve(S_safe, HP)  # Kᵀ = S⁻¹ H P⁻ (S symmetric), (N,T,m,d)
        K_pose = np.einsum("md,ntkd->ntmk", H, Kt)  # H K, (N,T,m,m)
        K_pose = np.where(r.updated[..., None, None], K_pose, 0.0)
        tr["prior"] = np.einsum("md,ntd->ntm", H, np.nan_to_num(r.x_prior))
        tr["innovation"] = r.y
        tr["gain"] = K_pose
        P = rts_smooth(r, self.spec).P if self.smoother else r.P
        tr["covariance"] = np.einsum("md,ntde,ke->ntmk", H, np.nan_to_num(P), H)
        tr["flipped"] = r.flipped
        return tr

    def predict(
        self,
        observation: ObsDict,
        state: Any = None,
        episode_start: npt.NDArray[np.bool_] | None = None,
        deterministic: bool = False,
    ) -> tuple[npt.NDArray[np.float32], Any]:
        """One KF step per call: predict, update with ``measurement`` where ``detected``.

        The step is the per-axis one (:class:`~agents.kalman.axis_step.AxisStepper`, the
        arithmetic of :meth:`estimate_arrays` frame by frame; one env in plain floats) when the
        spec splits per axis, else the dense :func:`~agents.kalman.filter.spec_step`.
        ``state`` is the :class:`~agents.kalman.axis_step.AxisState` (or :class:`KFState`)
        returned by the previous call (None: start new tracks); the tracks of envs whose
        observation has ``step`` 0 or whose ``episode_start``
        (n_envs,) is set restart (both autoreset modes, :mod:`agents.base`). Returns the
        filtered pose (4,) or (n_envs, 4), float32, and the new state.
        """
        if self.smoother:
            return super().predict(observation, state, episode_start, deterministic)
        require_observation_keys(observation, (OBS_MEASUREMENT, OBS_DETECTED), self.name)
        z = np.asarray(observation[OBS_MEASUREMENT], dtype=np.float64)
        single = z.ndim == 1
        z = z.reshape(-1, POSE_DIM)
        n = len(z)
        det = np.asarray(observation[OBS_DETECTED]).reshape(n) > 0.5
        t = (
            np.asarray(observation[OBS_WINDOW]).reshape(n, -1, POSE_DIM).shape[1]
            if OBS_WINDOW in observation
            else None
        )
        start = episode_starts(observation_steps(observation, n, t), episode_start, n)
        stepper = self._stepper()
        if stepper is not None:
            return self._predict_per_axis(stepper, observation, state, z, det, start, single)
        spec = self.spec
        if not isinstance(state, KFState) or len(state.x) != n or len(state.P) != n:
            st = spec.reset(n)
        else:
            st = KFState(state.x.copy(), state.P.copy(), state.started.copy(), state.fresh.copy())
            st.reset_where(start, spec)
        spec_step(spec, st, z, det)
        pose = spec.pose(st.x)
        if not st.started.all():
            pose[~st.started] = self._pre_start(observation, n)[~st.started]
        out = pose.astype(np.float32)
        return (out[0] if single else out), st

    def _stepper(self) -> AxisStepper | None:
        """The per-axis one-frame filter of the spec (None: it does not split; built once)."""
        cached = self.__dict__.get("_axis_stepper", False)
        if cached is False:
            blocks = axis_blocks(self.spec)
            cached = None if blocks is None else AxisStepper(self.spec, blocks)
            self.__dict__["_axis_stepper"] = cached
        return cached  # type: ignore[no-any-return]

    def _predict_per_axis(
        self,
        stepper: AxisStepper,
        observation: ObsDict,
        state: Any,
        z: FloatArray,
        det: BoolArray,
        start: BoolArray,
        single: bool,
    ) -> tuple[npt.NDArray[np.float32], Any]:
        """:meth:`predict` on the per-axis filter (:mod:`agents.kalman.axis_step`): the step of
        ``estimate_arrays`` frame by frame, one track in floats when ``n == 1``, else batched."""
        n = len(z)
        ok = det & np.all(np.isfinite(z), axis=-1)
        one = n == 1
        want = None if one else n
        if not isinstance(state, AxisState) or state.n != want:
            st = stepper.reset(want)
        else:
            st = state.copy()
            stepper.reset_where(st, bool(start[0]) if one else start)
        if one:
            d0 = bool(ok[0])
            zl = z[0].tolist() if d0 else [0.0] * POSE_DIM
            probe = stepper.probe(st, zl, d0)
            pose = np.asarray([stepper.step(st, probe)], dtype=np.float64)
            started = np.array([bool(st.started)])
        else:
            zz = np.where(ok[:, None], z, 0.0)
            probe = stepper.probe(st, [zz[:, a] for a in range(POSE_DIM)], ok)
            pose = np.stack(stepper.step(st, probe), axis=1)
            started = np.asarray(st.started, dtype=bool)
        if not started.all():
            pose[~started] = self._pre_start(observation, n)[~started]
        out = pose.astype(np.float32)
        return (out[0] if single else out), st

    def _pre_start(self, observation: ObsDict, n: int) -> FloatArray:
        """First valid measurement of the observed window per env (fallback if none)."""
        out = np.tile(pose_fallback(self.spec), (n, 1))
        if OBS_WINDOW not in observation or OBS_WINDOW_MASK not in observation:
            return out
        w = np.asarray(observation[OBS_WINDOW], dtype=np.float64).reshape(n, -1, POSE_DIM)
        m = np.asarray(observation[OBS_WINDOW_MASK]).reshape(n, -1) > 0.5
        first, has = first_valid(w, m)
        out[has] = first[has]
        return out


# --------------------------------------------------------------------------------------------
# factories
# --------------------------------------------------------------------------------------------


def resolve_scenario(scenario: str | None = None, train: Any = None, model: Any = None) -> str | None:
    """The scenario name from ``scenario``, else the training windows' source, else the model."""
    if scenario is not None:
        return scenario
    cfg = getattr(train, "config", None)
    if cfg is not None:
        for name, sc in SCENARIOS.items():
            if sc.source == cfg.source and sc.detector == cfg.detector:
                return name
        return "linear-gaussian" if cfg.source == "linear-gaussian" else None
    if model is not None:
        return "linear-gaussian"
    return None


def _noise_arg(noise: Any) -> KFNoise | None:
    """``noise=``: a :class:`KFNoise`, a dict of its fields (every key and value checked:
    :meth:`KFNoise.from_dict`) or None; anything else, an unknown field or a bad value is refused
    naming ``noise``."""
    if noise is None or isinstance(noise, KFNoise):
        return noise
    if not isinstance(noise, Mapping):
        shown = f"{noise!r}"[:80]
        raise TypeError(
            f"noise must be a KFNoise or a dict of its fields, got {shown} ({type(noise).__name__})"
        )
    try:
        return KFNoise.from_dict(dict(noise), source="noise")  # every key and value checked
    except (TypeError, ValueError) as exc:
        text = str(exc)
        raise type(exc)(text if "noise" in text else f"noise: {text}") from None


def _settings(scenario: str | None, model_name: str, kw: dict[str, Any]) -> FitSettings:
    s = default_settings(scenario, model_name, int(kw.get("yaw_order", 0)))
    over = {k: kw[k] for k in ("wrap_yaw", "heading_flip", "flip_mode", "depth_dependent")}
    return replace(s, **{k: v for k, v in over.items() if v is not None})


def make_model_based(
    model_name: str = "cv",
    *,
    smoother: bool = False,
    scenario: str | None = None,
    train: Any = None,
    model: Any = None,
    noise: Any = None,
    wrap_yaw: bool | None = None,
    heading_flip: bool | None = None,
    flip_mode: str | None = None,
    depth_dependent: bool | None = None,
    yaw_order: int = 0,
    **_: Any,
) -> KalmanAgent:
    """A model-based KF / RTS agent with generic (or given) noise (``kf-cv``, ``kf-ca``, …)."""
    sc = resolve_scenario(scenario, train, model)
    kw = dict(
        wrap_yaw=wrap_yaw,
        heading_flip=heading_flip,
        flip_mode=flip_mode,
        depth_dependent=depth_dependent,
        yaw_order=yaw_order,
    )
    s = _settings(sc, model_name, kw)
    nz = _noise_arg(noise) or (MONO_NOISE if s.depth_dependent else FIXED_NOISE)
    return KalmanAgent(spec_for(nz, s), smoother=smoother)


def make_tuned(
    model_name: str = "cv",
    *,
    smoother: bool = False,
    objective: str | None = None,
    scenario: str | None = None,
    train: Any = None,
    model: Any = None,
    params_path: str | None = None,
    maxiter: int = 200,
    fit_cache: str | None = None,
    **kw: Any,
) -> KalmanAgent:
    """A KF / RTS agent with fitted noise: stored values for a known scenario, else a fit on
    ``train`` (ML, then the paper loss of the filter/smoother; exact gradients, reused from the
    fit cache ``fit_cache`` when the same data was fitted before: :func:`agents.kalman.fastfit.fit_or_reuse`),
    else generic noise (warning). A stored fit of the world-frame filter (``SCENARIO@world``)
    becomes the agent's ``world_spec``, what it runs with in the world frame (:mod:`agents.frame`)."""
    obj = objective or ("paper-rts" if smoother else "paper-kf")
    sc = resolve_scenario(scenario, train, model)
    stored = load_tuned(sc, model_name, obj, params_path or PARAMS_PATH)
    over: dict[str, Any] = {
        k: kw[k] for k in ("wrap_yaw", "heading_flip", "flip_mode") if kw.get(k) is not None
    }
    if stored is None and params_path is not None and train is None:  # not generic noise instead
        held = sorted(read_params(params_path)["entries"])  # (a damaged or foreign file: named here)
        if sc is None:
            raise ValueError(
                f"{params_path} holds fits of scenario(s) {', '.join(held) or 'none'}: pass scenario= "
                "one of them to use it"
            )
        raise ValueError(
            f"{params_path} holds no {model_name}/{obj} fit of scenario {sc!r} (it holds "
            f"{', '.join(held) or 'none'}): fit it with `kalpose fit-kf {sc} --out RUN` (then "
            "params_path=RUN/kf_tuned.json), or drop params_path"
        )
    if stored is not None:
        nz, s = stored
        for key in ("yaw_order", "depth_dependent"):  # fixed by the fit (the noise was fitted with them)
            if kw.get(key) is not None and kw[key] != getattr(s, key):
                raise ValueError(
                    f"{key}={kw[key]!r} has no effect: the stored {model_name}/{obj} fit of scenario "
                    f"{sc!r} was made with {key}={getattr(s, key)!r}, and its settings win (only "
                    "wrap_yaw, heading_flip and flip_mode may be changed); drop it"
                )
        agent = KalmanAgent(spec_for(nz, replace(s, **over)), smoother=smoother)  # explicit options win
        assert sc is not None
        agent.fit_cost = fit_cost(sc, model_name, obj, params_path or PARAMS_PATH)
        world = load_tuned(frame_key(sc, "world"), model_name, obj, params_path or PARAMS_PATH)
        if world is not None:
            agent.world_spec = spec_for(world[0], replace(world[1], **over))
            agent.world_fit_cost = fit_cost(
                frame_key(sc, "world"), model_name, obj, params_path or PARAMS_PATH
            )
        return agent
    full = {k: kw.get(k) for k in ("wrap_yaw", "heading_flip", "flip_mode", "depth_dependent")}
    full["yaw_order"] = kw.get("yaw_order", 0)
    s = _settings(sc, model_name, full)
    if train is not None:
        from agents.kalman.fastfit import fit_or_reuse  # imports torch: only when fitting

        fit = fit_or_reuse(
            train.meas, train.detected, train.gt, s, objective=obj, maxiter=maxiter, cache=fit_cache
        )
        return KalmanAgent(spec_for(fit.noise, s), smoother=smoother)
    warnings.warn(
        f"no stored {model_name}/{obj} noise for scenario {sc!r} and no train= windows: "
        "using the generic noise (fit it with `kalpose fit-kf SCENARIO --out RUN`, or pass train=)",
        stacklevel=2,
    )
    nz = MONO_NOISE if s.depth_dependent else FIXED_NOISE
    return KalmanAgent(spec_for(nz, s), smoother=smoother)


def make_true(
    *, smoother: bool = False, model: Any = None, scenario: str | None = None, train: Any = None, **_: Any
) -> KalmanAgent:
    """KF / RTS with the linear-gaussian source's true model (default: the source's default
    ``LinearGaussianModel()``, which ``build_windows("linear-gaussian")`` uses).

    Only the linear-gaussian source has a true model: without ``model=``, a ``scenario`` (or
    ``train`` windows) of another source is refused rather than filtered with a made-up model.
    """
    if model is None:
        if scenario is None and train is None:
            raise ValueError(
                "kf-true / rts-true need the true model: model= (the linear-gaussian windows' "
                "ds.model) or scenario='linear-gaussian' (its default LinearGaussianModel())"
            )
        sc = resolve_scenario(scenario, train)
        if (scenario is not None or train is not None) and sc != "linear-gaussian":
            what = f"scenario {scenario!r}" if scenario is not None else f"{train.config.source} windows"
            raise ValueError(
                f"kf-true / rts-true use the source's true model, and only the linear-gaussian "
                f"scenario has one (got {what}); use kf-cv-tuned / rts-cv-tuned"
            )
        model = LinearGaussianModel()
    agent = KalmanAgent(spec_from_linear_gaussian(model), smoother=smoother)
    agent.smooths_files = False  # the linear-gaussian source's true model: no detector's files
    return agent


#: The keyword arguments of the model-based and the tuned factories (besides the common ones).
SETTING_KEYWORDS = ("wrap_yaw", "heading_flip", "flip_mode", "depth_dependent", "yaw_order")
MODEL_BASED_KEYWORDS = ("noise", *SETTING_KEYWORDS)
TUNED_KEYWORDS = ("objective", "maxiter", "fit_cache", *SETTING_KEYWORDS)


def _register() -> None:
    register_agent("kf-cv", lambda **kw: make_model_based("cv", **kw), MODEL_BASED_KEYWORDS)
    register_agent("kf-ca", lambda **kw: make_model_based("ca", **kw), MODEL_BASED_KEYWORDS)
    register_agent("rts-cv", lambda **kw: make_model_based("cv", smoother=True, **kw), MODEL_BASED_KEYWORDS)
    register_agent("kf-cv-tuned", lambda **kw: make_tuned("cv", **kw), TUNED_KEYWORDS)
    register_agent("rts-cv-tuned", lambda **kw: make_tuned("cv", smoother=True, **kw), TUNED_KEYWORDS)
    register_agent("kf-true", lambda **kw: make_true(**kw))
    register_agent("rts-true", lambda **kw: make_true(smoother=True, **kw))


_register()
