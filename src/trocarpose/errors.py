"""Errors that the CLI reports as one line, without a traceback."""


class TrocarposeError(Exception):
    """Bad input or an unmet requirement, reported to the user as a single line.

    Raise it with a message that names the offending file/value and the problem, e.g.
    ``TrocarposeError(f"{path}: camera matrix must be 3x3, got 2x3")``.
    """
