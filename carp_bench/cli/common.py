"""What every command shares: the :class:`Command` record, the common arguments (one
meaning and one validation each) and the CLI's result tables."""

from __future__ import annotations

import argparse
import math
import os
import re
import tempfile
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from carp_bench.scenarios import DEFAULT_SCENARIO
from carp_bench.tables import format_table, write_output
from carp_bench.world import DEFAULT_BACKEND

__all__ = ["Command", "CommandParser", "Flag", "in_cli_words", "HelpFormatter", "default_text", "add_scenario", "add_seed", "add_hold_steps", "add_episodes",
           "add_backend", "add_executor", "add_progress", "positive_int", "nonnegative_int", "finite_float",
           "output_file", "output_dir", "write_output",
           "summary_row", "summary_columns", "TABLE_METRICS", "format_table"]


@dataclass(frozen=True)
class Command:
    """One ``carp-bench NAME`` subcommand.

    ``help`` is its line in ``carp-bench --help``; ``example`` (one or more command lines)
    is shown at the end of ``carp-bench NAME --help``; ``configure(parser)`` adds its
    arguments and ``run(args)`` runs it, returning the exit status.
    """

    name: str
    help: str
    example: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    description: str | None = None


@dataclass(frozen=True)
class Flag:
    """How the command line sets a parameter: ``text`` as typed (``--trial-s``, or a
    positional's name), the ``dest`` argparse stores it under, and whether it is a
    ``switch`` (no value: ``--overwrite``)."""

    text: str
    dest: str
    switch: bool = False


class CommandParser(argparse.ArgumentParser):
    """The parser of ``carp-bench`` and of each of its commands (their subcommands' too):
    an ``ArgumentParser`` that knows which flag sets each parameter of the package, so that
    an error the package raises names the flag the user typed (:func:`in_cli_words`).

    An option's parameter is its ``dest`` (``--trial-s`` sets ``trial_s``); where the
    package calls it otherwise, ``add_argument(..., feeds="speed_mps")`` says so. A
    positional argument is named as the usage line names it (its metavar, else its dest).
    """

    def __init__(self, *args, **kwargs):
        #: Parameter name -> the flag that sets it (filled by :meth:`add_argument`, which
        #: the base class's ``__init__`` already calls for ``--help``).
        self.flag_of: dict[str, Flag] = {}
        super().__init__(*args, **kwargs)
        # ``args._parser``: the parser of the command that ran (a subparser's default is
        # set last), for its flags and its defaults
        self.set_defaults(_parser=self)

    def add_argument(self, *args, feeds: str | None = None, **kwargs):
        action = super().add_argument(*args, **kwargs)
        if action.option_strings:
            flag = Flag(max(action.option_strings, key=len), action.dest, action.nargs == 0)
        else:
            flag = Flag(action.metavar if isinstance(action.metavar, str) else action.dest,
                        action.dest)
        if action.dest != "help":
            self.flag_of[action.dest] = flag
        if feeds is not None:
            self.flag_of[feeds] = flag
        return action


def in_cli_words(message: str, flag_of: dict[str, Flag]) -> str:
    """``message`` (an error the package raised) with each ``parameter=value`` of a
    parameter that a flag sets (:attr:`CommandParser.flag_of`) written as typed:
    ``trial_s=-1.0 is invalid`` becomes ``--trial-s -1.0 is invalid``, a switch's
    ``overwrite=True`` becomes ``--overwrite``. A name within another (``--policy=``,
    ``design.trial_s=``, a study design's field) is not a flag's and is left as it is."""
    if not flag_of:
        return message
    names = "|".join(re.escape(n) for n in sorted(flag_of, key=len, reverse=True))

    def typed(m: re.Match) -> str:
        flag, value = flag_of[m.group(1)], m.group(2) or ""
        if flag.switch and value:
            return flag.text
        return f"{flag.text} {value}"

    return re.sub(rf"(?<![\w.-])({names})=(True\b)?", typed, message)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The help layout of every ``carp-bench`` parser: descriptions and examples as
    written, and each option's default after its help, ``(default: 50)``
    (:func:`default_text`). An option whose default is None, False or empty has no such
    note; its help says what happens without it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        shown = default_text(action)
        if shown is None or "%(default)" in text:
            return text
        return f"{text} (default: {shown.replace('%', '%%')})"

    def _split_lines(self, text: str, width: int) -> list[str]:
        # wrapped at spaces only: ids and options such as carp/Ring-v0 or --hold-steps
        # stay whole (argparse's wrapper also breaks after hyphens)
        return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False)


def default_text(action: argparse.Action) -> str | None:
    """How ``--help`` shows ``action``'s default: as typed on the command line (a list
    of several values space-separated), or None where there is nothing to show (None,
    False, an empty string or list, a flag, ``--help`` itself)."""
    value = action.default
    if (value is None or value is False or value is argparse.SUPPRESS or action.nargs == 0
            or (isinstance(value, (str, list, tuple)) and not value)):
        return None
    if isinstance(value, (list, tuple)):
        return " ".join(str(v) for v in value)
    return str(value)


def _int_type(minimum: int, what: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum:
            raise argparse.ArgumentTypeError(f"{text!r} is invalid; allowed: {what}")
        return value

    parse.__name__ = "int"
    return parse


positive_int = _int_type(1, "an int >= 1")
nonnegative_int = _int_type(0, "an int >= 0")


def finite_float(text: str) -> float:
    """An argparse type: a finite number (``nan`` and ``inf`` are refused)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is invalid; allowed: a finite number")
    return value


finite_float.__name__ = "float"


def _cannot_make_files_in(folder: Path) -> str | None:
    """Why no file can be made in the existing ``folder``, or None: this user may not write
    to it (``os.access``), or the file system refuses a file there (``/proc``, a read-only
    mount: tried with a temporary file that is removed at once, since root passes every
    ``os.access`` check)."""
    if not os.access(folder, os.W_OK | os.X_OK):
        return "is a folder this user cannot write to"
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as err:
        return f"is a folder where no file can be made ({err.strerror or err})"
    return None


def _blocking_ancestor(path: Path) -> tuple[Path, str] | None:
    """The first ancestor of ``path`` that exists, with why nothing can be made under it
    (a file, not a folder; a folder where no file can be made), or None."""
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                return parent, "is a file, not a folder"
            why = _cannot_make_files_in(parent)
            return None if why is None else (parent, why)
    return None


def output_file(text: str) -> Path:
    """An argparse type for a file a command writes (``--json``, ``--markdown``,
    ``--plot``): refused as the arguments are read, before any work, when it is a folder,
    sits under a file, or this user may not write it or its nearest existing folder; its
    missing folders are made when it is written. A run must not end in a traceback after
    its work with nothing saved."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a folder; allowed: a file path")
    if path.exists() and not os.access(path, os.W_OK):
        raise argparse.ArgumentTypeError(f"{text!r} is a file this user cannot write to; "
                                         "allowed: a writable file path")
    blocking = _blocking_ancestor(path)
    if blocking is not None:
        raise argparse.ArgumentTypeError(f"{text!r} cannot be written: {str(blocking[0])!r} "
                                         f"{blocking[1]}; allowed: a file path under a "
                                         "folder (missing folders are made)")
    return path


def output_dir(text: str) -> Path:
    """An argparse type for a folder a command writes into (``--out`` of a sweep, a
    training run, a study): refused before any work when it is an existing file, sits
    under one, or this user may not write to it or its nearest existing folder; it is
    made when written."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a file; allowed: a folder (made if "
                                         "missing)")
    if path.is_dir():  # it exists: only it need take files
        why = _cannot_make_files_in(path)
        if why is not None:
            raise argparse.ArgumentTypeError(f"{text!r} {why}; allowed: a writable folder "
                                             "(made if missing)")
        return path
    blocking = _blocking_ancestor(path)
    if blocking is not None:
        raise argparse.ArgumentTypeError(f"{text!r} cannot be made: {str(blocking[0])!r} "
                                         f"{blocking[1]}; allowed: a folder path")
    return path


def _scenario_id(text: str) -> str:
    from carp_bench.scenarios import get_scenario

    try:
        return get_scenario(text).id
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _backend(text: str) -> str:
    from carp_bench.extras import MissingExtraError, require_backend
    from carp_bench.world import BACKENDS

    if text not in BACKENDS:
        raise argparse.ArgumentTypeError(f"{text!r} is unknown; allowed: {sorted(BACKENDS)}")
    try:  # checked as the arguments are read: before any work
        require_backend(text, f"--backend {text}")
    except MissingExtraError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text


def _executor(text: str) -> str:
    from carp_bench.executors import EXECUTORS
    from carp_bench.extras import MissingExtraError, require_extras

    if text not in EXECUTORS:
        raise argparse.ArgumentTypeError(f"{text!r} is unknown; allowed: {list(EXECUTORS)}")
    if text == "ray":
        try:
            require_extras("ray", for_what="--executor ray")
        except MissingExtraError as err:
            raise argparse.ArgumentTypeError(str(err)) from None
    return text


def add_scenario(p: argparse.ArgumentParser, default: str = DEFAULT_SCENARIO,
                 help: str = "registered scenario id (see `carp-bench list`)",
                 many: bool = False) -> None:
    """``--scenario``: a registered scenario id (one, or ``many``: a list, ``default``
    then the list of that one id)."""
    p.add_argument("--scenario", type=_scenario_id, nargs="+" if many else None,
                   default=[default] if many else default, help=help)


def add_seed(p: argparse.ArgumentParser, default: int = 0,
             help: str = "run seed; the episode seeds derive from it") -> None:
    p.add_argument("--seed", type=nonnegative_int, default=default, help=help)


def add_hold_steps(p: argparse.ArgumentParser, default, many: bool = False,
                   help: str | None = None, **feeds) -> None:
    """``--hold-steps``: the hold length δ in simulation steps (one, or ``many``);
    ``feeds="holds"`` where the command passes it on under that name
    (:class:`CommandParser`)."""
    help = help or ("hold length(s) δ in simulation steps (e.g. 50 70 100)" if many
                    else "hold length δ in simulation steps")
    p.add_argument("--hold-steps", type=positive_int, nargs="+" if many else None,
                   default=default, help=help, **feeds)


def add_episodes(p: argparse.ArgumentParser, default: int | None,
                 help: str = "episodes per hold length") -> None:
    p.add_argument("--episodes", type=positive_int, default=default, help=help)


def add_backend(p: argparse.ArgumentParser, default: str | None = DEFAULT_BACKEND,
                help: str = "simulation backend: numba (compiled, the default), numpy (the "
                            "reference), sumo, traci, highway (see carp_bench.world)") -> None:
    p.add_argument("--backend", type=_backend, default=default, help=help)


def add_executor(p: argparse.ArgumentParser, default: str = "local",
                 what: str = "batches of episodes") -> None:
    """``--executor``, ``--workers`` and ``--address``: where ``what`` runs
    (:func:`carp_bench.executors.map_unordered`); ``default`` is ``--executor``'s."""
    from carp_bench.executors import EXECUTORS

    p.add_argument("--executor", type=_executor, choices=EXECUTORS, default=default,
                   help=f"where {what} run: local: worker processes on this machine (one "
                        "per core); ray: Ray tasks (a local Ray instance, or --address); "
                        "serial: this process")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="worker processes (default: cores)")
    p.add_argument("--address", default=None, help="Ray cluster address (with --executor ray)")


def check_executor_options(args: argparse.Namespace) -> None:
    """``ValueError`` when ``--address`` or ``--workers`` is given with an executor that
    does not read it (``--address``: ray only; ``--workers``: not serial): it would be
    ignored, silently. Commands without :func:`add_executor` pass."""
    executor = getattr(args, "executor", None)
    if executor is None:
        return
    if getattr(args, "address", None) and executor != "ray":
        raise ValueError(f"--address is for --executor ray (got --executor {executor}); "
                         "allowed: --executor ray --address HOST:PORT, or no --address")
    if getattr(args, "workers", None) is not None and executor == "serial":
        raise ValueError("--workers is for --executor local or ray (got --executor serial, "
                         "which runs in this process); allowed: --executor local --workers N")


def add_progress(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")


#: The metrics (names in :data:`carp_bench.scoring.metrics.METRICS`) of the CLI's result
#: tables, in column order; headings and cells come from the metrics table.
TABLE_METRICS = ("cf", "mu", "sigma", "system_mean_speed_mps", "advice_jumps", "collided")


#: The columns that lead the summary table of a penetration task (several advised vehicles).
TASK_METRICS = ("system_cf", "advised_cf")


def summary_columns(task: bool = False) -> list[tuple[str, str]]:
    """``(key, heading)`` of the CLI's summary table (:func:`summary_row`); with ``task``
    (a scenario of several advised vehicles) the system score and the advised vehicles'
    mean CF first, and the ego metrics headed as the first advised vehicle's (which they
    are: a record's ``cf``, ``mu`` … are its; every vehicle's are in its ``advised``)."""
    from carp_bench.scoring.metrics import metric

    def heading(name: str) -> str:  # a task's ego metrics are its first advised vehicle's
        own = task and name in TABLE_METRICS and name not in ("collided",) \
            and not name.startswith("system_")
        return metric(name).label + (" (1st advised)" if own else "")

    names = (TASK_METRICS if task else ()) + TABLE_METRICS
    return ([("policy", "policy"), ("hold", "δ"), ("n", "episodes")]
            + [(name, heading(name)) for name in names] + [("failed", "failed")])


def summary_row(label: str, hold_steps: int, summary: dict) -> dict:
    """One row of :func:`summary_columns` from :func:`carp_bench.scoring.metrics.summarise`
    (or the leaderboard's aggregates, which share the keys); a figure of one episode that
    did not fail is its value alone, with no ``± std``."""
    from carp_bench.scoring.metrics import metric

    ok = summary["episodes"] - summary.get("failed", 0)
    row = {"policy": label, "hold": str(hold_steps), "n": str(summary["episodes"]),
           "failed": str(summary.get("failed", 0))}
    for name in TASK_METRICS + TABLE_METRICS:
        m = metric(name)
        row[name] = m.format(summary.get(m.aggregate_key), ok)
    return row
