"""A stand-in for a function that raises KeyboardInterrupt on its n-th call, as a Ctrl-C arriving
there would (for the tests of what each command keeps when interrupted), or that sends the
process a real SIGTERM there."""

from __future__ import annotations


def _ctrl_c():
    raise KeyboardInterrupt


def _sigterm():
    import os
    import signal

    os.kill(os.getpid(), signal.SIGTERM)  # the `trocarpose` command's handler raises its stop here
    raise AssertionError("SIGTERM did not stop the command")


def ctrl_c_on_call(real, n: int, after: bool = False, stop=_ctrl_c):
    """``real`` (a function, or a method taken from its class), except that call ``n`` stops
    (``stop()``, a Ctrl-C by default): before running ``real``, or after it with ``after=True``
    (its work done, its result not yet returned)."""
    calls = []

    def wrapper(*args, **kwargs):
        calls.append(1)
        if len(calls) == n and not after:
            stop()
        out = real(*args, **kwargs)
        if len(calls) == n:
            stop()
        return out

    return wrapper


def sigterm_on_call(real, n: int, after: bool = False):
    """As :func:`ctrl_c_on_call`, but call ``n`` sends this process a real SIGTERM, which the
    ``trocarpose`` command's own handler turns into its stop (as systemd or ``kill`` would)."""
    return ctrl_c_on_call(real, n, after, stop=_sigterm)
