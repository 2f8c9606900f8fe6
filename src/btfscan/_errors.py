"""Errors that reach the user: the CLI prints them as one line and exits non-zero."""


class BtfscanError(Exception):
    """A problem with the user's input data or environment, with a message that says
    which file, frame or field is at fault and what was expected (exit status 1)."""

    exit_code = 1


class UsageError(BtfscanError):
    """A command-line option with a value the command cannot use (exit status 2, as argparse's)."""

    exit_code = 2
