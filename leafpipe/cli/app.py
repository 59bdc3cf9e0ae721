"""The ``leafpipe`` command line: the parser, built explicitly from each command group's module, and
:func:`main`, which maps errors to exit status.

Each subcommand's ``cmd_*`` reads as numbered phases: parse, load and validate the shot, choose the
backend, run the stage, write outputs atomically. Bad input prints one located line and exits 2;
a run-time failure exits 1 with the reason on the last line. Nothing outside :mod:`leafpipe.cli`
imports it.
"""

from __future__ import annotations

import argparse
import sys

from leafpipe import __version__
from leafpipe.cli import asset, bench, cache, core, farm, render, sim
from leafpipe.errors import InputError, LeafpipeError


class _Parser(argparse.ArgumentParser):
    """argparse with the project's bad-input contract: one line on stderr naming the command and
    the option (``leafpipe render: argument --spp: invalid int value: 'x' (see --help)``), exit 2,
    instead of argparse's usage block followed by the error. Subcommand parsers inherit it."""

    def error(self, message):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="leafpipe", allow_abbrev=False,
        description="Falling leaves for film: simulate (Li et al. 2015 on Dr.Jit), path trace (Mitsuba 3) "
                    "to multi-layer EXRs, cache to USD, and split shots into render-farm jobs.",
        epilog="Every command takes --help. Bad input: one located line, exit status 2.")
    parser.add_argument("--version", action="version", version=f"leafpipe {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    core.add_commands(sub)
    sim.add_commands(sub)
    bench.add_commands(sub)
    render.add_commands(sub)
    cache.add_commands(sub)
    farm.add_commands(sub)
    asset.add_commands(sub)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM (a farm cancelling the task): unwinds like Ctrl-C, so temporary outputs are removed."""


def _on_sigterm(signum, frame):
    raise Terminated()


def check_defines(argv: list[str]) -> None:
    """``-D KEY`` without ``=VALUE`` is refused by name (argparse would only say "unrecognized
    arguments" about the value that follows)."""
    for i, a in enumerate(argv):
        value = argv[i + 1] if a == "-D" and i + 1 < len(argv) else (a[2:] if a.startswith("-D") and a != "-D" else None)
        if value is not None and "=" not in value:
            raise InputError(f"-D {value}: expected KEY.PATH=VALUE (e.g. -D render.spp=4)")


def main(argv: list[str] | None = None) -> int:
    # 1. parse arguments (unknown or mistyped flags are errors, never swallowed)
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        check_defines(argv)
    except InputError as e:
        print(f"leafpipe: {e}", file=sys.stderr)
        return 2
    args = build_parser().parse_args(argv)
    args.argv = argv                       # the command line stamped into outputs (options.command_line)
    # 2. run the command; map errors to exit status (SIGTERM unwinds like Ctrl-C: writers clean up)
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return int(args.func(args) or 0)
    except InputError as e:
        print(f"leafpipe: {e}", file=sys.stderr)
        return 2
    except LeafpipeError as e:
        print(f"leafpipe: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # file system at run time (unwritable or non-directory output...): one line
        where = f": {e.filename}" if e.filename else ""
        print(f"leafpipe: error: {e.strerror or e}{where}", file=sys.stderr)
        return 1
    except Terminated:
        print("leafpipe: terminated (SIGTERM); no partial output left", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("leafpipe: interrupted", file=sys.stderr)
        return 130
    except RuntimeError as e:      # Dr.Jit re-raises an interrupt in a traced loop as RuntimeError
        stop = _interrupt_in(e)
        if stop is None:
            raise
        terminated = isinstance(stop, Terminated)
        print("leafpipe: terminated (SIGTERM); no partial output left" if terminated else "leafpipe: interrupted",
              file=sys.stderr)
        return 143 if terminated else 130


def _interrupt_in(e: BaseException) -> KeyboardInterrupt | None:
    """The Ctrl-C or SIGTERM behind ``e`` (its chain of causes), if there is one."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


if __name__ == "__main__":
    sys.exit(main())
