"""Errors that reach the user: the CLI prints them and exits non-zero."""


class BtfscanError(Exception):
    """A problem with the user's input or environment, with a message that says
    which file, frame or field is at fault and what was expected."""

    exit_code = 2
