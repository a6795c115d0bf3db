"""Subcommands of the ``sunstage`` CLI; each module exposes ``register(subparsers)``."""
