"""A stand-in for a function that raises KeyboardInterrupt on its n-th call, as a Ctrl-C arriving
there would (for the tests of what each command keeps when interrupted)."""

from __future__ import annotations


def ctrl_c_on_call(real, n: int, after: bool = False):
    """``real`` (a function, or a method taken from its class), except that call ``n`` raises
    KeyboardInterrupt: before running ``real``, or after it with ``after=True`` (its work done,
    its result not yet returned)."""
    calls = []

    def wrapper(*args, **kwargs):
        calls.append(1)
        if len(calls) == n and not after:
            raise KeyboardInterrupt
        out = real(*args, **kwargs)
        if len(calls) == n:
            raise KeyboardInterrupt
        return out

    return wrapper
