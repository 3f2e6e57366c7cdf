"""The ``kinemetric`` command.

Library subcommands live here; the service and worker add theirs (``serve``, ``worker``,
``import``…) through the entry-point group ``kinemetric.commands``: each entry point names a
function ``register(subparsers)`` that adds one subparser and sets ``func`` on it. So this module
never imports the service, and the dependency keeps pointing one way.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from importlib.metadata import entry_points

__all__ = ["main", "build_parser"]

Register = Callable[[argparse._SubParsersAction], None]

_LIBRARY_COMMANDS: tuple[str, ...] = (
    "kinemetric.commands.inspect:register",
    "kinemetric.commands.features:register",
    "kinemetric.commands.evaluate:register",
    "kinemetric.commands.remote:register",
    "kinemetric.commands.demo:register",
)


_OWN_PACKAGES = frozenset({"kinemetric", "service", "worker"})
#: The extra that brings a third-party package (``service`` for any other).
_EXTRA_OF = {"matplotlib": "eval"}


def _load(spec: str) -> Register | None:
    module_name, _, attr = spec.partition(":")
    try:
        module = __import__(module_name, fromlist=[attr])
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):
            return None  # command not built yet
        raise
    return getattr(module, attr)


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser with every available subcommand."""
    parser = argparse.ArgumentParser(
        prog="kinemetric", description="Motion-capture retrieval under a learned distance."
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for spec in _LIBRARY_COMMANDS:
        register = _load(spec)
        if register is not None:
            register(sub)
    for ep in sorted(entry_points(group="kinemetric.commands"), key=lambda e: e.name):
        try:
            register = ep.load()
        except ModuleNotFoundError as exc:  # the library installed without the [service] extra
            _register_missing(sub, ep.name, exc)
            continue
        register(sub)
    return parser


def _register_missing(sub: argparse._SubParsersAction, name: str, exc: ModuleNotFoundError) -> None:
    """Add command ``name`` that only says which extra it needs (its module did not import)."""
    message = (
        f"kinemetric {name}: needs {exc.name!r}, which is not installed: "
        "pip install 'kinemetric[service]'"
    )
    parser = sub.add_parser(name, help="(needs the [service] extra)", add_help=False)
    parser.add_argument("rest", nargs=argparse.REMAINDER)

    def run(_args: argparse.Namespace) -> int:
        print(message, file=sys.stderr)  # noqa: T201
        return 2

    parser.set_defaults(func=run)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except ModuleNotFoundError as exc:
        top = (exc.name or "").split(".")[0]
        if not top or top in _OWN_PACKAGES:
            raise  # a bug, not a missing extra
        extra = _EXTRA_OF.get(top, "service")
        print(  # noqa: T201
            f"kinemetric {args.command}: needs {top!r}, which is not installed: "
            f"pip install 'kinemetric[{extra}]'",
            file=sys.stderr,
        )
        return 2


if __name__ == "__main__":
    sys.exit(main())
