"""The ``linebackend`` command line: an argparse builder and thin ``run(args)`` layers.

Each subcommand lives in its own module ``linebackend.commands.<name>`` exposing
``add_parser(subparsers)`` (builds its parser and sets ``func``) and a ``run(args) -> int``.
The library functions they call are testable without argparse. Known errors
(:class:`linebackend.errors.LineBackendError` and ``OSError``) become a one-line message on
stderr and exit code 2; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from linebackend import __version__
from linebackend.errors import LineBackendError

# Subcommand modules, in the order ``--help`` lists them. A module missing from this checkout is
# skipped so that a partial install still offers the rest.
SUBCOMMAND_MODULES: tuple[str, ...] = (
    "linebackend.commands.demo",
    "linebackend.commands.simulate",
    "linebackend.commands.refine",
    "linebackend.commands.evaluate",
    "linebackend.commands.replay",
    "linebackend.commands.regress",
    "linebackend.commands.sweep",
)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """Build the top-level parser with every available subcommand.

    ``only``: the name of one subcommand (its module's last name): only that module is
    imported and only its parser added (:func:`main`, once it knows the command: the other
    commands' modules cost 0.075 s of imports and 8 MB of memory per run, measured — the
    simulator with OpenCV, the regression suite). An unknown name builds the full parser.
    """
    names = [module_name.rsplit(".", 1)[-1] for module_name in SUBCOMMAND_MODULES]
    modules = SUBCOMMAND_MODULES
    if only is not None and only in names:
        modules = (SUBCOMMAND_MODULES[names.index(only)],)
    parser = argparse.ArgumentParser(
        prog="linebackend",
        description="Factor-graph line SLAM backend (Plücker lines, GTSAM, iSAM2).",
    )
    parser.add_argument("--version", action="version", version=f"linebackend {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name in modules:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue
            raise
        module.add_parser(subparsers)
    return parser


def _command_name(arguments: Sequence[str]) -> str | None:
    """Return the subcommand named in ``arguments``, ``None`` if there is none.

    It is the first argument that is not an option (the top-level options take no values).
    """
    for argument in arguments:
        if not argument.startswith("-"):
            return argument
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``linebackend`` console script; returns the exit code."""
    arguments = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_command_name(arguments))
    args = parser.parse_args(arguments)
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except (LineBackendError, OSError) as exc:
        if args.debug:
            raise
        print(f"linebackend {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
