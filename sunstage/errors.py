"""Errors a user can act on; the CLI prints their message without a traceback."""


class SunstageError(Exception):
    """Base class: the message says what went wrong and what to do about it."""
