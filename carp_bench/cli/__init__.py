"""The ``carp-bench`` command line: the top layer, imported by nothing in the package.

    carp-bench evaluate osl --scenario carp/Ring-v0 --hold-steps 50 --episodes 20 --seed 0
    carp-bench submit --builtin rp
    carp-bench reproduce table1
    carp-bench list

:func:`build_parser` builds the parser from the explicit list :data:`COMMAND_MODULES`
(each module's ``COMMANDS``, see :class:`carp_bench.cli.common.Command`); :func:`main`
registers the built-in policies (:func:`carp_bench.load_builtin_policies`), parses and
runs. A ``ValueError``, ``TypeError`` or :class:`~carp_bench.extras.MissingExtraError`
(a command checks the extras it needs before its work starts) from a command is printed
as ``carp-bench: error: ...`` with exit status 2, each ``parameter=value`` in it of a
parameter that a flag sets written as that flag (:func:`~carp_bench.cli.common.in_cli_words`); Ctrl-C as ``carp-bench: interrupted``
with exit status 130 (SIGTERM exits with 143), after the command has stopped its workers.
"""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn, Sequence

from carp_bench.cli import evaluate, experiments, human, leaderboard, plot, training
from carp_bench.cli.common import (Command, CommandParser, HelpFormatter, check_executor_options,
                                   in_cli_words)
from carp_bench.executors import freeze_for_exit

__all__ = ["main", "console_main", "build_parser", "COMMAND_MODULES", "commands"]

#: The command groups, in the order ``carp-bench --help`` lists them.
COMMAND_MODULES = (evaluate, leaderboard, plot, training, experiments, human)


def commands() -> list[Command]:
    """Every subcommand, in :data:`COMMAND_MODULES` order."""
    return [c for module in COMMAND_MODULES for c in module.COMMANDS]


def build_parser() -> argparse.ArgumentParser:
    from carp_bench import __version__

    parser = CommandParser(
        prog="carp-bench", formatter_class=HelpFormatter,
        description="Score, train and compare advisors for cooperative advisory driving "
                    "(`carp-bench COMMAND --help` for each command's arguments and an example).",
        epilog="examples:\n" + "\n".join(f"  {c.example.splitlines()[0]}" for c in commands()))
    parser.add_argument("--version", action="version", version=f"carp-bench {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for cmd in commands():
        p = sub.add_parser(cmd.name, help=cmd.help,
                           description=cmd.description or cmd.help[:1].upper() + cmd.help[1:] + ".",
                           epilog="example:\n  " + cmd.example.replace("\n", "\n  "),
                           formatter_class=HelpFormatter)
        cmd.configure(p)
        p.set_defaults(_run=cmd.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from carp_bench.baselines import load_builtin_policies

    load_builtin_policies()
    from carp_bench.extras import MissingExtraError

    args = build_parser().parse_args(argv)
    try:
        check_executor_options(args)
        return args._run(args)
    except (ValueError, TypeError, MissingExtraError) as err:
        print(f"carp-bench: error: {in_cli_words(str(err), args._parser.flag_of)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C: the command has stopped its workers and kept its files
        print("carp-bench: interrupted", file=sys.stderr)
        return 130


def console_main(argv: Sequence[str] | None = None) -> NoReturn:
    """The ``carp-bench`` executable and ``python -m carp_bench``: :func:`main`, then exit
    with its status, what is alive frozen first
    (:func:`carp_bench.executors.freeze_for_exit`: the shutdown's collections took 0.3 s
    of an ``evaluate``'s exit, now 0.1 s). Called from Python, use :func:`main`, which
    returns."""
    code = main(argv)
    freeze_for_exit()
    sys.exit(code)
