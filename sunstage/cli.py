"""The ``sunstage`` command line: one entry point, one module per subcommand."""

from __future__ import annotations

import argparse
import importlib
import sys

from sunstage.errors import SunstageError
from sunstage.xla_flags import (
    prefer_fast_compilation,
    restart_with_malloc_tunables,
    use_compilation_cache,
)

# Each module in sunstage.commands defines ``register(subparsers)``, which adds its
# subcommand and sets ``func`` (taking the parsed namespace, returning an exit code); a
# command that times its own compilations also sets ``compilation_cache=False``.
COMMAND_MODULES = (
    "bench", "demo", "evaluate", "export", "fit", "model", "olat", "prepare", "relight", "synth",
    "view",
)  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="sunstage",
        description="Relightable 3D faces from a selfie video filmed in sunlight.",
    )
    parser.set_defaults(compilation_cache=True)  # sunstage.xla_flags.use_compilation_cache
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"sunstage.commands.{name}").register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the process exit code.

    ``argv`` None means the process's own arguments: the process is the command, and it
    first restarts itself under glibc malloc tunables (:mod:`sunstage.xla_flags`).
    """
    if argv is None:
        restart_with_malloc_tunables()
    prefer_fast_compilation()  # before anything starts JAX's backend
    args = build_parser().parse_args(argv)
    if args.compilation_cache:
        use_compilation_cache()
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except SunstageError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
