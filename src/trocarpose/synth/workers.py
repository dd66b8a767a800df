"""The default number of synth worker processes (its own module: ``trocarpose --help`` reads it
without importing the generator, the renderer and trimesh)."""

import os


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)
