"""``kalpose smooth`` on the command line: its arguments and handler (what it does to the files:
:mod:`train.smooth`, whose docstring is the command's ``--help``).

:func:`add_smooth_parser` adds the command to ``kalpose`` (:mod:`train.cli`); :func:`run_smooth`
makes the agent (named, with ``--scenario`` / ``--weights`` fits, or self-fitted on the input
files, :mod:`agents.selffit`) and smooths the files in this process
(:func:`train.smooth.smooth_directory`) or over workers (:mod:`train.smooth_engine`, ``--jobs`` /
``--engine``). Kept apart from :mod:`train.smooth` because the engines import that module's
per-file smoothing.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Final

from agents import make_agent
from kalpose_env.atomic import check_output_folder
from kalpose_env.linking import LINK_PRESETS, LinkSettings
from train import smooth
from train.cli_args import int_at_least, non_negative_int, output_dir, positive_float
from train.commands import command_help
from train.smooth import smooth_directory
from train.smooth_engine import add_engine_arguments, smooth_with_engine, uses_engine
from train.track_estimates import FALLBACK_AGENT, GROUP_BYTES, SmoothSettings, needs_fallback

logger = logging.getLogger(__name__)

#: ``kalpose smooth --help``: :mod:`train.smooth`'s docstring without its closing note on the modules.
HELP: Final[str] = (smooth.__doc__ or "").partition("\nRunning the agent on the linked tracks")[0]


def weights_kwargs(run: str | Path | None, agent: str = "", scenario: str = "SCENARIO") -> dict[str, Any]:
    """Agent keyword arguments that load learned weights and noise fits from a run directory
    (``agent`` reading KF fits: ``RUN/kf_tuned.json`` must exist, :func:`train.cli_args.check_run_fits`)."""
    if run is None:
        return {}
    d = Path(run)
    if not d.is_dir():
        raise FileNotFoundError(f"--weights run directory not found: {d}")
    from train.cli_args import check_run_fits

    check_run_fits(d, [agent], scenario)
    kw: dict[str, Any] = {"checkpoint": str(d)}
    if (d / "kf_tuned.json").is_file():
        kw["params_path"] = str(d / "kf_tuned.json")
    return kw


def _scenario_choices() -> tuple[str, ...]:
    """``--scenario``: a checked choice, as in ``compare`` and ``fit-kf`` (a typo is refused, not
    smoothed with generic noise)."""
    from agents.agent_keywords import PSEUDO_SCENARIOS
    from kalpose_env.scenarios import SCENARIOS

    return (*SCENARIOS, *PSEUDO_SCENARIOS)


def add_smooth_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``smooth`` command to ``subparsers`` (from ``ArgumentParser.add_subparsers``)."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "smooth",
        help=command_help("smooth"),
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--detections", type=Path, required=True, help="folder of NNNN.txt result files")
    p.add_argument(
        "--agent",
        default=None,
        help="agent name (see kalpose compare), e.g. rts-robust-tuned; default: the self-fitted robust "
        "smoother (self-fit) without --scenario / --weights, rts-robust-tuned with them",
    )
    p.add_argument(
        "--fit",
        type=Path,
        default=None,
        help="a stored self-fit (kalpose fit --out RUN) instead of fitting on the input files",
    )
    p.add_argument("--out", type=output_dir, required=True, help="folder for the smoothed NNNN.txt files")
    p.add_argument(
        "--scenario",
        default=None,
        choices=_scenario_choices(),
        help="whose shipped weights / noise fits to use (default: none, the noise is fitted on the input "
        "files; with --agent alone: kitti-mono, said in one log line)",
    )
    p.add_argument("--weights", type=Path, default=None, help="training-run directory with weights and fits")
    p.add_argument("--sequences", type=non_negative_int, nargs="+", default=None, help="only these sequences")
    p.add_argument(
        "--window",
        type=int_at_least(2),
        default=None,
        help=f"frames per window T of windowed agents (default: {DEFAULT_WINDOW})",
    )
    p.add_argument(
        "--link",
        choices=("auto", *sorted(LINK_PRESETS)),
        default="auto",
        help="association gates: auto (chosen from the files' depth jitter, default), mono (image-based "
        "detectors) or lidar (tighter)",
    )
    p.add_argument(
        "--max-gap",
        type=non_negative_int,
        default=LinkSettings.max_gap,
        help="missed frames bridged in a track",
    )
    p.add_argument(
        "--train-seed", type=non_negative_int, default=0, help="training seed of shipped learned weights"
    )
    p.add_argument(
        "--frame",
        choices=("camera", "world"),
        default=None,
        help="filter in the camera or the world frame (world needs --ego-poses); default: the agent's "
        "(the camera frame without --ego-poses)",
    )
    p.add_argument("--ego-poses", type=Path, default=None, help="folder of NNNN.txt ego poses (T_world_cam)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a non-empty --out whole (without it a non-empty --out is refused); the files are "
        "written into a temporary folder beside --out and renamed into place only when all succeeded",
    )
    p.add_argument(
        "--group-mb",
        type=positive_float,
        default=GROUP_BYTES / 2**20,
        help="MiB of result files smoothed as one batch: the tracks of a batch's files share the agent's "
        "batched calls (faster), each batch is one task of --jobs / --engine ray, memory grows with it "
        "(about 14 MB per MiB) "
        f"(default {GROUP_BYTES / 2**20:g})",
    )
    add_engine_arguments(p)  # --jobs, --engine, --ray-address (train/smooth_engine.py)
    p.set_defaults(func=run_smooth)
    return p


def _group_bytes(ns: argparse.Namespace) -> int:
    """``--group-mb`` in bytes (at least one)."""
    return max(1, round(ns.group_mb * 2**20))


def run_smooth(ns: argparse.Namespace) -> int:
    """Handler of ``kalpose smooth``."""
    engine = uses_engine(ns)  # --jobs N / --engine ray (options checked before any agent is made)
    window_given = ns.window is not None
    if ns.window is None:
        ns.window = DEFAULT_WINDOW
    refuse_inputs_inside_out(ns)
    if Path(ns.out).resolve() == Path(ns.detections).resolve():
        raise ValueError(
            f"--out must differ from --detections ({ns.detections}): the input files would be overwritten"
        )
    check_output_folder(ns.out, ns.overwrite)  # a non-empty --out: refused before any work
    if not Path(ns.detections).is_dir():
        raise FileNotFoundError(f"detections directory not found: {ns.detections}")
    link_name = ns.link if ns.link != "auto" else None
    files_grade: str | None = None  # "lidar" / "mono" from the files' depth jitter, once measured
    if link_name is None:
        from agents.selffit.data import detector_grade

        files_grade = detector_grade(ns.detections, ns.sequences)
        link_name = files_grade or "mono"
        logger.info("--link auto: %s gates (from the files' depth jitter)", link_name)
    if self_fit_mode(ns):
        return _smooth_self_fit(ns, engine, link_name, files_grade)
    if ns.fit is not None:
        raise ValueError(f"smooth: --fit has no effect with --agent {ns.agent}; drop it (or drop --agent)")
    refuse_without_effect(ns)
    if ns.agent is None:
        ns.agent = RECOMMENDED_AGENT
    if ns.scenario is None:
        ns.scenario = DEFAULT_SCENARIO
        if ns.weights is None and ns.agent not in UNFITTED_AGENTS:
            logger.info(
                "%s: no --scenario: the %s fits and weights are used (these files' own noise: drop "
                "--agent, or kalpose fit)",
                ns.agent,
                DEFAULT_SCENARIO,
            )
    if ns.agent not in UNFITTED_AGENTS:
        warn_other_grade(ns, files_grade)
    kwargs: dict[str, Any] = {"scenario": ns.scenario, **weights_kwargs(ns.weights, ns.agent, ns.scenario)}
    if ns.train_seed:
        kwargs["train_seed"] = ns.train_seed
    frame = ns.frame
    if frame is None and ns.ego_poses is None:  # no ego poses: a world-default agent smooths in the camera
        frame = "camera"
    agent = make_agent(ns.agent, frame=frame, **kwargs)
    if not agent.smooths_files:
        raise ValueError(
            f"smooth: {ns.agent} needs a simulated scenario's hidden truth and cannot smooth detection "
            "files; leave --agent out (self-fit) or name a smoother"
        )
    if ns.scenario == "linear-gaussian" and ns.agent not in UNFITTED_AGENTS:
        raise ValueError(
            f"smooth: --scenario linear-gaussian has fits and weights of the linear-gaussian toy model's "
            f"tracks (4 independent random-walk axes), not of a detector: {ns.agent} would smooth these "
            "files with them; name the scenario of your detector, or leave --agent out (self-fit)"
        )
    if ns.train_seed and not list(getattr(agent, "train_seeds", []) or []):
        raise ValueError(
            f"smooth: --train-seed has no effect with {ns.agent} (it has no training seeds); drop it"
        )
    from train.agent_runs import check_trained_window
    from train.track_estimates import takes_whole_tracks

    if takes_whole_tracks(agent) and window_given:
        raise ValueError(
            f"smooth: --window has no effect with {ns.agent} (it smooths whole tracks, not windows); drop it"
        )
    check_trained_window(agent, ns.window)  # a network trained on another T: refused
    link = replace(LINK_PRESETS[link_name], max_gap=ns.max_gap)
    fallback = None
    if needs_fallback(agent):
        fallback = make_agent(FALLBACK_AGENT, frame=agent.frame, **kwargs)
        logger.info(
            "%s: tracks shorter than T = %d frames are smoothed by %s (%s frame, the %s fit): the EDLKF "
            "networks are worse than raw on shorter windows",
            ns.agent,
            ns.window,
            FALLBACK_AGENT,
            agent.frame,
            ns.scenario,
        )
    settings = SmoothSettings(window=ns.window, link=link, fallback=fallback, group_bytes=_group_bytes(ns))
    if engine:  # the same batches of files as one process, spread over workers (train/smooth_engine.py)
        stats = smooth_with_engine(ns, agent, frame, kwargs, settings)
    else:
        stats = smooth_directory(
            agent, ns.detections, ns.out, ns.sequences, settings, ns.ego_poses, overwrite=ns.overwrite
        )
    print(stats.summary())
    print(f"wrote {stats.files} files to {ns.out}")
    return 0


#: ``--window`` when not given: the paper's T.
DEFAULT_WINDOW: Final[int] = 20
#: Agents that read neither weights nor fits (``--weights`` has no effect on them).
UNFITTED_AGENTS: Final[tuple[str, ...]] = ("raw", "kf-cv", "rts-cv", "kf-ca")


#: What each depth grade of :attr:`kalpose_env.scenarios.Scenario.grade` means, for the warning.
GRADE_WORDS: Final[dict[str, str]] = {
    "lidar": "a LiDAR-grade detector (depth jitter below 1.5 %)",
    "mono": "an image-based detector (depth jitter of a few %)",
}


def warn_other_grade(ns: argparse.Namespace, files_grade: str | None) -> None:
    """One warning when the files' depth precision (their depth jitter,
    :func:`agents.selffit.data.detector_grade`) is not the one ``--scenario``'s fits are for: a
    monocular scenario's noise on LiDAR files (or the reverse) smooths them with another
    detector's noise, often worse than raw."""
    from kalpose_env.scenarios import SCENARIOS

    grade = SCENARIOS[ns.scenario].grade if ns.scenario in SCENARIOS else None
    if grade is None:
        return
    if files_grade is None:
        from agents.selffit.data import detector_grade

        files_grade = detector_grade(ns.detections, ns.sequences)
    if files_grade is not None and files_grade != grade:  # None: too few detections to tell
        logger.warning(
            "--scenario %s: its fits are for %s, but these files look like %s (their frame-to-frame "
            "depth jitter): another detector's noise can make them worse than raw; drop --agent and "
            "--scenario to fit these files' own noise (self-fit), or name the scenario of this detector",
            ns.scenario,
            GRADE_WORDS[grade],
            GRADE_WORDS[files_grade],
        )


def refuse_inputs_inside_out(ns: argparse.Namespace) -> None:
    """An input folder at or inside ``--out`` is refused: ``--overwrite`` replaces ``--out`` whole
    and would delete it (``--out`` equal to ``--detections`` has its own message, below)."""
    out = Path(ns.out).resolve()
    for option, value in (
        ("--detections", ns.detections),
        ("--ego-poses", ns.ego_poses),
        ("--weights", ns.weights),
        ("--fit", ns.fit),
    ):
        if value is None:
            continue
        p = Path(value).resolve()
        if option == "--detections" and p == out:
            continue
        if p == out or out in p.parents:
            raise ValueError(
                f"smooth: {option} {value} is inside --out {ns.out}: the output folder is replaced whole "
                "(--overwrite deletes what it holds); give an --out outside the inputs"
            )


def refuse_without_effect(ns: argparse.Namespace) -> None:
    """Options of a named-agent ``smooth`` that would be ignored or that cannot apply to files."""
    if ns.agent is None and ns.weights is not None:
        raise ValueError(
            "smooth: --weights RUN needs --agent (the agent whose weights or fits RUN holds); for a "
            "`kalpose fit` run, pass --fit RUN without --agent"
        )
    if ns.agent in UNFITTED_AGENTS and ns.weights is not None:
        raise ValueError(f"smooth: --weights has no effect with {ns.agent} (it reads no fits); drop it")
    if ns.frame == "camera" and ns.ego_poses is not None:
        raise ValueError("smooth: --ego-poses has no effect with --frame camera; drop one of them")
    if ns.scenario == "self-fit" and ns.weights is None:
        raise ValueError(
            "smooth: --scenario self-fit names the fits of a `kalpose fit` run: give --weights RUN, or "
            "--fit RUN without --agent"
        )


#: The agent ``smooth`` runs without ``--agent`` when it uses shipped or stored fits.
RECOMMENDED_AGENT: Final[str] = "rts-robust-tuned"
#: The scenario of ``--agent`` without ``--scenario`` / ``--weights`` (one log line says so).
DEFAULT_SCENARIO: Final[str] = "kitti-mono"
#: ``--agent`` names of the self-fitted smoothers (:class:`agents.selffit.SelfFitAgent`).
SELF_FIT_AGENTS: Final[dict[str, str]] = {"self-fit": "robust", "self-fit-cv": "cv"}


def self_fit_mode(ns: argparse.Namespace) -> bool:
    """Whether ``smooth`` runs a self-fitted smoother: ``--agent self-fit[-cv]``, or no ``--agent``,
    ``--scenario`` and ``--weights`` (then the files' own noise is fitted first), or ``--fit RUN``
    without ``--agent``."""
    if ns.agent in SELF_FIT_AGENTS:
        return True
    return ns.agent is None and ((ns.scenario is None and ns.weights is None) or ns.fit is not None)


def _smooth_self_fit(
    ns: argparse.Namespace, engine: bool, link_name: str, files_grade: str | None = None
) -> int:
    """``smooth`` with a self-fit: fitted on the input files (one progress line with the fitted
    noise), or read from ``--fit RUN`` and checked against the files' fingerprint."""
    from agents.selffit import SelfFitAgent, check_fingerprint, link_directory, read_fit, self_fit_files

    for option, given in (
        ("--scenario", ns.scenario is not None),
        ("--weights", ns.weights is not None),
        ("--frame world", ns.frame == "world"),
        ("--ego-poses", ns.ego_poses is not None),
        ("--jobs / --engine", engine),
        ("--train-seed", bool(ns.train_seed)),
    ):
        if given:
            raise ValueError(
                f"smooth: {option} has no effect with the self-fitted smoother (camera frame, one "
                "process); drop it, or name an --agent"
            )
    kind = SELF_FIT_AGENTS.get(ns.agent or "self-fit", "robust")
    t0 = time.perf_counter()
    if ns.fit is not None:
        fit = read_fit(ns.fit)
        tracks, scores = link_directory(ns.detections, link_name, ns.sequences)
        warnings = check_fingerprint(fit, tracks, scores)
        fitted_on = fit.info.get("link")  # the gates (detector grade) of the files it was fitted on
        if fitted_on in GRADE_WORDS and files_grade in GRADE_WORDS and fitted_on != files_grade:
            warnings.append(
                f"it was fitted on files of {GRADE_WORDS[fitted_on]}, but these look like "
                f"{GRADE_WORDS[files_grade]}: another detector's noise can make them worse than raw; fit "
                "these files (drop --fit)"
            )
        for w in warnings:
            logger.warning("--fit %s: %s", ns.fit, w)
        logger.info("using the self-fit of %s: %s", ns.fit, fit.summary())
    else:
        logger.info("no --scenario / --fit: fitting the noise of these files first (no labels) …")
        fit, line = self_fit_files(ns.detections, link=link_name, sequences=ns.sequences)
        logger.info("%s (%.0f s)", line, time.perf_counter() - t0)
    agent = SelfFitAgent(fit, kind)
    link = replace(LINK_PRESETS[link_name], max_gap=ns.max_gap)
    settings = SmoothSettings(window=ns.window, link=link, fallback=None, group_bytes=_group_bytes(ns))
    stats = smooth_directory(
        agent, ns.detections, ns.out, ns.sequences, settings, None, overwrite=ns.overwrite
    )
    print(stats.summary())
    print(f"wrote {stats.files} files to {ns.out} ({agent.name}: {fit.summary()})")
    return 0
