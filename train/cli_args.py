"""Argparse building blocks of every ``kalpose`` subcommand: the parser class and the option types.

Two promises of the command line live here:

* **``--help`` shows what an option takes.** :class:`KalposeParser` (the class of the top-level
  parser and, through ``add_subparsers(parser_class=...)``, of every subcommand) formats help with
  :class:`HelpFormatter`: descriptions as written (line breaks kept) and ``(default: …)`` after
  every option's help unless the help already says its default. Options with a fixed set of
  values use ``choices=`` (shown as ``{a,b,c}``).
* **A bad value is refused before any work starts, naming the option.** The ``type=`` functions
  below (:func:`non_negative_int`, :func:`positive_int`, :func:`int_list`, :func:`output_file`, …)
  raise :class:`argparse.ArgumentTypeError`; the parser then prints one line,
  ``kalpose: error: --seed: must be an integer >= 0, got '-1' (see 'kalpose compare --help')``,
  and exits with status 2 — while parsing, before a dataset is built or a file written (no usage
  block: :meth:`KalposeParser.error`). A value outside
  ``choices=`` is answered in the library's own words (``unknown value 'x'; valid: a, b``).

Output paths are checked without side effects: :func:`output_file` and :func:`output_dir` accept
a path whose nearest existing ancestor is a writable directory (the writers create the missing
folders) and refuse one under a file, in a read-only folder, or of the wrong kind (a directory
given as a file, a file given as a directory).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, NoReturn


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Descriptions kept as written, and ``(default: …)`` after each option's help.

    The default is not repeated when the help text already mentions it (``default`` in the text),
    nor shown for flags (``store_true``) and required options; a ``None`` default reads
    ``(default: not set)``.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if "default" in text.lower() or "%(default)" in text:
            return text
        if isinstance(action.default, bool) or action.default is argparse.SUPPRESS or action.required:
            return text
        if not action.option_strings and action.nargs not in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return text
        if action.default is None:
            return text + " (default: not set)"
        return text + " (default: %(default)s)"


class KalposeParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` with :class:`HelpFormatter` and the library's wording for a value
    outside ``choices=``."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        fmt = kwargs.get("formatter_class")
        if fmt is None or fmt in (argparse.HelpFormatter, argparse.RawDescriptionHelpFormatter):
            kwargs["formatter_class"] = HelpFormatter
        super().__init__(*args, **kwargs)
        # On every (sub)command, so ``kalpose compare -v`` works as ``kalpose -v compare``; SUPPRESS
        # keeps a subcommand's absent flag from overwriting the top-level one.
        self.add_argument(
            "-v", "--verbose", action="count", default=argparse.SUPPRESS, help="more progress lines (DEBUG)"
        )
        self.add_argument(
            "-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="warnings and errors only"
        )

    def error(self, message: str) -> NoReturn:
        """One line on stderr and exit status 2: ``kalpose: error: --seed: must be an integer >= 0,
        got '-1' (see 'kalpose compare --help')`` — not argparse's usage block before it (4–24
        lines that push the reason off the screen). The option comes first, without argparse's
        ``argument`` prefix; the hint names the (sub)command whose ``--help`` lists the options."""
        text = " ".join(message.split())
        if text.startswith("argument "):
            text = text[len("argument ") :]
        top = self.prog.split()[0] if self.prog else "kalpose"
        self.exit(2, f"{top}: error: {text} (see '{self.prog} --help')\n")

    def _check_value(self, action: argparse.Action, value: Any) -> None:
        if action.choices is not None and value not in action.choices:
            valid = ", ".join(map(str, action.choices))
            raise argparse.ArgumentError(action, f"unknown value {value!r}; valid: {valid}")


# ---------------------------------------------------------------------------- value types
def _int(text: str) -> int:
    try:
        return int(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None


def non_negative_int(text: str) -> int:
    """An integer ≥ 0 (seeds, indices, counts that may be zero)."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer ≥ 1 (iterations, steps, sizes)."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


def int_at_least(low: int) -> Callable[[str], int]:
    """A type: an integer ≥ ``low`` (e.g. a window of at least 2 frames)."""

    def parse(text: str) -> int:
        value = _int(text)
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text!r}")
        return value

    parse.__name__ = f"int>={low}"
    return parse


def _float(text: str) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0 (learning rates, scales, clipping thresholds)."""
    value = _float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    """A finite number ≥ 0 (weight decay, rates that may be zero)."""
    value = _float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}")
    return value


def open_fraction(text: str) -> float:
    """A number strictly between 0 and 1 (a held-out fraction)."""
    value = _float(text)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1), got {text!r}")
    return value


def int_list(text: str) -> tuple[int, ...]:
    """Comma-separated integers ≥ 0, e.g. ``0,1,2`` (at least one)."""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts:
        raise argparse.ArgumentTypeError(f"must be comma-separated integers >= 0, got {text!r}")
    out = []
    for part in parts:
        try:
            value = int(part)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be comma-separated integers >= 0, got {text!r} ({part!r} is not an integer)"
            ) from None
        if value < 0:
            raise argparse.ArgumentTypeError(f"must be comma-separated integers >= 0, got {text!r}")
        out.append(value)
    return tuple(out)


def sequence_items(text: str) -> tuple[int, ...]:
    """One item of ``--sequences 1 4 11`` (or ``1,4,11``): KITTI sequence indices ≥ 0."""
    try:
        return int_list(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(
            f"must be sequence indices (integers >= 0, e.g. 1 4 11), got {text!r}"
        ) from None


def flatten(items: Iterable[tuple[int, ...]] | None) -> tuple[int, ...] | None:
    """``--sequences`` parsed with :func:`sequence_items` (one tuple per word) as one tuple."""
    if not items:
        return None
    return tuple(v for item in items for v in item)


def name_list(valid: Callable[[], Iterable[str]], what: str) -> Callable[[str], tuple[str, ...]]:
    """A type: comma-separated names, each one of ``valid()`` (called at parse time, so a registry
    filled on import is read when the option is parsed); ``what`` names them in the message."""

    def parse(text: str) -> tuple[str, ...]:
        names = tuple(a.strip() for a in text.split(",") if a.strip())
        if not names:
            raise argparse.ArgumentTypeError(f"needs at least one {what} name, got {text!r}")
        known = list(valid())
        unknown = [n for n in names if n not in known]
        if unknown:
            raise argparse.ArgumentTypeError(
                f"unknown {what}(s) {', '.join(unknown)}; valid {what}s: {', '.join(known)}"
            )
        return names

    parse.__name__ = f"{what} list"
    return parse


def _writable_ancestor(path: Path) -> None:
    """Refuse ``path`` unless its nearest existing ancestor is a directory this process may write."""
    parent = path.parent
    while not parent.exists():
        if parent.parent == parent:
            break
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise argparse.ArgumentTypeError(
            f"cannot write {str(path)!r}: {str(parent)!r} is a file, not a folder"
        )
    if not os.access(parent, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(
            f"cannot write {str(path)!r}: folder {str(parent)!r} is not writable"
        )


def output_file(text: str) -> Path:
    """A file to write (``--json``): not a directory, under a folder that exists or can be made."""
    if not text.strip():
        raise argparse.ArgumentTypeError("must be a file path, got an empty string")
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a folder; give a file path")
    if path.exists() and not os.access(path, os.W_OK):
        raise argparse.ArgumentTypeError(f"cannot write {text!r}: the file is read-only")
    _writable_ancestor(path)
    return path


def output_dir(text: str) -> Path:
    """A folder to write into (``--out``): a directory, or a path where one can be made."""
    if not text.strip():
        raise argparse.ArgumentTypeError("must be a folder path, got an empty string")
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a file; give a folder path")
    if path.is_dir():
        if not os.access(path, os.W_OK | os.X_OK):
            raise argparse.ArgumentTypeError(f"cannot write into {text!r}: the folder is not writable")
        return path
    _writable_ancestor(path)
    return path


def existing_dir(text: str) -> Path:
    """A folder that must exist (an input directory)."""
    path = Path(text)
    if not path.is_dir():
        what = "is a file, not a folder" if path.exists() else "does not exist"
        raise argparse.ArgumentTypeError(f"{text!r} {what}")
    return path


def one_name(valid: Callable[[], Iterable[str]], what: str) -> Callable[[str], str]:
    """A type: one name of ``valid()`` (read at parse time), e.g. ``--agent``."""

    def parse(text: str) -> str:
        known = list(valid())
        if text not in known:
            raise argparse.ArgumentTypeError(f"unknown {what} {text!r}; valid {what}s: {', '.join(known)}")
        return text

    parse.__name__ = what
    return parse


def agent_names() -> list[str]:
    """The registered agent names (imports :mod:`agents` when first asked, at parse time)."""
    from agents import agent_names as names

    return list(names())


# ---------------------------------------------------------------------------- running a command
#: Agents that read KF noise fits (``params_path``): with ``--weights RUN`` they read ``RUN/kf_tuned.json``.
KF_FIT_AGENTS: tuple[str, ...] = ("kf-cv-tuned", "rts-cv-tuned")


def check_run_fits(run: Path, agents: Iterable[str], scenario: str) -> None:
    """``--weights RUN`` with an agent that reads KF noise fits needs ``RUN/kf_tuned.json``: without
    it the agent would quietly run on the shipped fits (or fit on the fly), not on the run's.

    Raises:
        FileNotFoundError: naming the missing file, the agents and how to make it.
    """
    needs = sorted({a for a in agents if a in KF_FIT_AGENTS})
    fits = Path(run) / "kf_tuned.json"
    if needs and not fits.is_file():
        raise FileNotFoundError(
            f"--weights {run}: {fits} not found, and {', '.join(needs)} "
            f"{'reads its' if len(needs) == 1 else 'read their'} KF noise fit from it; make it "
            f"with `kalpose fit-kf {scenario} --out {run}`, or drop --weights to use the shipped fits"
        )


def library_errors() -> tuple[type[BaseException], ...]:
    """What a command may raise for a bad input, answered as one line and exit status 2: a bad value
    (``ValueError``, which includes :class:`~kalpose_env.store.ArtifactError`,
    :class:`~agents.checkpoint.CheckpointError` and :class:`~kalpose_env.kitti.KittiFormatError`),
    a wrong keyword (``TypeError``), a missing or unwritable file (``OSError``), a non-finite loss
    (``FloatingPointError``) and a failed sub-command (``CalledProcessError``)."""
    import subprocess

    from kalpose_env.kitti import KittiFormatError
    from kalpose_env.store import ArtifactError

    return (
        ValueError,
        TypeError,
        OSError,
        ArtifactError,
        KittiFormatError,
        FloatingPointError,
        subprocess.CalledProcessError,
    )


class _StderrHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """A log handler that writes to the *current* ``sys.stderr`` (tests swap it between calls)."""

    _kalpose = True

    @property  # type: ignore[override]
    def stream(self) -> object:
        return sys.stderr

    @stream.setter
    def stream(self, value: object) -> None:
        pass


#: Loggers of KalPose's own packages (the CLI sets their level; third-party ones stay at WARNING).
PACKAGE_LOGGERS = ("kalpose", "kalpose_env", "agents", "train", "benchmarks")


def configure_logging(verbose: int = 0, quiet: bool = False) -> None:
    """Progress lines of the library (``logging`` INFO) to stderr as plain messages; ``-v``: DEBUG,
    ``-q``: warnings only. Idempotent: one handler, however often ``main`` runs."""
    root = logging.getLogger()
    if not any(getattr(h, "_kalpose", False) for h in root.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(message)s"))
        root.addHandler(handler)
    level = logging.WARNING if quiet else (logging.DEBUG if verbose > 0 else logging.INFO)
    for name in PACKAGE_LOGGERS:
        logging.getLogger(name).setLevel(level)


def _command_parser(parser: argparse.ArgumentParser, command: str | None) -> argparse.ArgumentParser:
    """The subparser of ``command`` (so an error's hint names ``kalpose COMMAND --help``), else ``parser``."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction) and command in action.choices:
            sub: argparse.ArgumentParser = action.choices[command]
            return sub
    return parser


def run_main(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` with ``parser`` and run the chosen handler (``ns.func``); returns the exit status.

    0 or the handler's status on success; argparse's status for ``--help`` (0) or a refused option
    (2, its message already printed); 2 with one plain line ``error: …`` on stderr for any
    :func:`library_errors` (never wrapped at the terminal width: a path must stay copyable);
    ``128 + signal`` when a training run was stopped by a signal or ^C. A handler with
    ``passthrough=True`` in its defaults gets the unparsed rest of ``argv`` as a second argument.
    """
    try:
        ns, rest = parser.parse_known_args(argv)
        if rest and not getattr(ns, "passthrough", False):
            _command_parser(parser, getattr(ns, "command", None)).error(
                f"unrecognized arguments: {' '.join(rest)}"
            )
    except SystemExit as exc:  # --help (0) or a refused option (2): argparse has printed why
        return exc.code if isinstance(exc.code, int) else 2
    configure_logging(getattr(ns, "verbose", 0), getattr(ns, "quiet", False))
    try:
        if getattr(ns, "passthrough", False):
            return int(ns.func(ns, rest))
        return int(ns.func(ns))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 128 + signal.SIGINT
    except Exception as exc:
        signum = getattr(exc, "signum", None)  # a run stopped by a signal (TrainingInterrupted)
        if isinstance(signum, int):
            print(f"stopped: {' '.join(str(exc).split())}", file=sys.stderr)
            return 128 + signum
        if isinstance(exc, library_errors()):
            print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
            return 2
        raise
