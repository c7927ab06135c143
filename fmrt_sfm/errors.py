"""Errors a user can act on: the CLI prints them as one line (file + what to do), no traceback."""


class UserError(Exception):
    """Bad input or environment: message names the file/argument and what to do."""
