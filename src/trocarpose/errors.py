"""Errors that the CLI reports as one line, without a traceback."""


class TrocarposeError(Exception):
    """Bad input or an unmet requirement, reported to the user as a single line.

    Raise it with a message that names the offending file/value and the problem, e.g.
    ``TrocarposeError(f"{path}: camera matrix must be 3x3, got 2x3")``.
    """


def is_finite_number(v) -> bool:
    """A finite real number (int, float or a numpy scalar), not a bool, a string or None: what a
    value read from JSON or given as an option must be before it is used as a number."""
    import numpy as np

    return (isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
            and bool(np.isfinite(v)))
