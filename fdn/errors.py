"""Errors caused by user input. The CLI prints them as one line, without a traceback."""


class UserError(Exception):
    """Bad input (a file, a field, an option): the message names it."""
