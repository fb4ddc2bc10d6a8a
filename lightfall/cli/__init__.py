"""The ``lightfall`` command line.

Each subcommand is a module of this package with ``register(subparsers)``,
which adds its parser and sets ``func`` to a callable taking the parsed arguments and returning
an exit code. User mistakes raise :class:`~lightfall.errors.LightfallError`; they are printed as
one line, ``lightfall: error: ...``, with exit code 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import math
import pkgutil
import sys

import warp as wp

from lightfall import __version__
from lightfall.errors import LightfallError
from lightfall.signals import Interrupted, signal_guard

#: The order subcommands are listed in ``--help``; any other module of this package follows.
COMMAND_ORDER = ["run", "assemble", "job", "view", "preview", "stats", "classify", "db", "wind", "blender_script"]


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line errors."""

    def error(self, message):  # noqa: D102 - argparse API
        raise LightfallError(f"{self.prog}: {message}")


def finite_float(text: str) -> float:
    """argparse type: a finite float."""
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return x


def positive_float(text: str) -> float:
    """argparse type: a finite float > 0."""
    x = finite_float(text)
    if x <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return x


def build_parser(argv: list[str] | None = None) -> ArgumentParser:
    """The command line's parser. Each subcommand's module is imported to register it (and with
    it what that command runs); for ``argv`` naming a subcommand only that one is, so that a
    command loads only its own libraries; otherwise (``--help``, none, an unknown name) all."""
    parser = ArgumentParser(prog="lightfall", description="Falling lightweight bodies for visual effects (Xie & Miyata 2013).")
    parser.add_argument("--version", action="version", version=f"lightfall {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=ArgumentParser)
    names = [m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_")]
    names.sort(key=lambda n: (COMMAND_ORDER.index(n) if n in COMMAND_ORDER else len(COMMAND_ORDER), n))
    named = next((a.replace("-", "_") for a in argv or () if not a.startswith("-")), None)
    if named in names:
        names = [named]
    for name in names:
        importlib.import_module(f"lightfall.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``lightfall`` console script: every command runs under the one
    signal guard (lightfall.signals); a signal ends it with exit 128 + its number."""
    try:
        with signal_guard:
            return _main(argv)
    except Interrupted as e:
        print(f"lightfall: interrupted ({e})", file=sys.stderr)
        return 128 + e.signum
    except KeyboardInterrupt:  # not the main thread: no guard, Python's own SIGINT
        print("lightfall: interrupted", file=sys.stderr)
        return 130


def _main(argv) -> int:
    try:
        parser = build_parser(sys.argv[1:] if argv is None else argv)
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        if args.command not in ("classify", "stats"):  # the others run Warp kernels: keep its banner off stdout

            wp.config.log_level = wp.LOG_WARNING
        return int(args.func(args) or 0)
    except LightfallError as e:
        print(f"lightfall: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 1
    except OSError as e:  # a file system's refusal no command foresaw (full, read-only): one line
        where = f"{e.filename}: " if e.filename else ""
        print(f"lightfall: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except Exception:
        if signal_guard.raised and not signal_guard.committed:  # a library wrapped the signal's exception
            raise Interrupted(signal_guard.signum) from None
        raise


if __name__ == "__main__":
    sys.exit(main())
