"""Errors that the CLI turns into one clear line and exit code 2."""


class ColonMapperError(Exception):
    """A problem with the user's input (a file, a value, a model): reported as one line, exit 2."""

    exit_code = 2


class UsageError(ColonMapperError):
    """Wrong command-line usage."""
