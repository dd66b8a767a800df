"""Errors that the CLI reports as one line, without a traceback."""


class TrocarposeError(Exception):
    """Bad input or an unmet requirement, reported to the user as a single line.

    Raise it with a message that names the offending file/value and the problem, e.g.
    ``TrocarposeError(f"{path}: camera matrix must be 3x3, got 2x3")``.
    """


def is_finite_number(v) -> bool:
    """A finite real number (int, float or a numpy scalar), not a bool, a string or None: what a
    value read from JSON or given as an option must be before it is used as a number."""
    import math

    import numpy as np

    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        return False
    try:  # math, not numpy: a JSON integer beyond 2**64 makes numpy's isfinite raise
        return math.isfinite(float(v))
    except OverflowError:  # an integer no float can hold: no usable number
        return False


def require_torch(what: str = "training"):
    """``import torch`` for training and export, or a one-line TrocarposeError naming the extra
    that brings it (inference runs on ONNX Runtime alone, so a runtime install has no torch)."""
    try:
        import torch
    except ImportError:
        raise TrocarposeError(f"{what} needs PyTorch: pip install 'trocarpose[train]'") from None
    return torch


# Set while a `trocarpose` command runs (cli.main): notes then go to the terminal beside the
# progress bars; used as a library, they go to the "trocarpose" logger instead.
CLI_RUNNING = {"depth": 0}
# Set by a command's --no-progress for its run (cli.main): every progress bar of the library
# stays off (a batch job's log is not filled with bar redraws), whatever the call site asks.
PROGRESS_OFF = {"off": False}


def no_progress() -> bool:
    """Whether the running command was given --no-progress (a tqdm ``disable=`` term)."""
    return PROGRESS_OFF["off"]


def tell(message: str) -> None:
    """A note or warning for the user.  Inside a ``trocarpose`` command: one line on stderr that
    may come while a progress bar is drawn, through ``tqdm.write`` (it clears the bars, writes the
    line and draws them again, so the line does not land in a bar's).  Used as a library: a
    WARNING on the ``logging.getLogger("trocarpose")`` logger, which a controller process can
    route or silence (with no handler set up, it is written on stderr as in a command).  While a
    command runs (in any thread of the process), its notes are the command's."""
    import sys

    if CLI_RUNNING["depth"] == 0:
        import logging

        log = logging.getLogger("trocarpose")
        if not log.isEnabledFor(logging.WARNING):
            return
        if log.hasHandlers():
            log.warning(message)
            return
        # no logging set up: what Python's last-resort handler would print, but clear of any bar
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is a runtime dependency; a bare library use may lack it
        print(message, file=sys.stderr)
        return
    tqdm.write(message, file=sys.stderr)


class Terminated(KeyboardInterrupt):
    """SIGTERM (systemd, a ROS launch file, ``docker stop``, ``kill``), raised in the main thread by
    the ``trocarpose`` command.  A KeyboardInterrupt, so that everything that keeps its work on
    Ctrl-C (eval, predict, training checkpoints, the stream's end message) keeps it here too."""


# Set by the ``trocarpose`` command's SIGTERM handler (and cleared when a command starts), so that
# a command that keeps its work when stopped can say how it was stopped.
SIGTERM_SEEN = {"seen": False}


def to_devnull(fd: int) -> None:
    """Point file descriptor ``fd`` at /dev/null (a terminal that hung up, a pipe whose reader has
    gone): later writes, Python's own flush at exit included, go nowhere instead of failing."""
    import os

    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, fd)
    finally:
        os.close(null)


def stop_word(exc: BaseException | None = None) -> str:
    """How the running command was stopped (``exc``: the KeyboardInterrupt caught, if at hand),
    for its messages: "terminated" (SIGTERM) or "interrupted" (Ctrl-C)."""
    return "terminated" if isinstance(exc, Terminated) or SIGTERM_SEEN["seen"] else "interrupted"
