"""Synthetic trocar datasets: random scenes, procedural backgrounds, camera effects, BOP/COCO output.

Entry points: :func:`generate` with a :class:`SynthConfig` (what ``trocarpose synth`` runs),
:class:`ImageSynthesizer` for one image at a time, :func:`make_contact_sheet` to look at a dataset.

Imported on first use (PEP 562): the generator pulls in the renderer and trimesh (~0.5 s), which
every ``trocarpose`` command paid for while its parser was built (``synth.cli`` is in this package).
"""

import importlib

_LAZY = {"make_contact_sheet": "contact_sheet", "ImageSynthesizer": "generator", "SynthConfig": "generator",
         "SynthReport": "generator", "generate": "generator"}

__all__ = ["ImageSynthesizer", "SynthConfig", "SynthReport", "generate", "make_contact_sheet"]


# submodules, reachable as attributes as before (trocarpose.synth.scene after `import trocarpose.synth`)
_SUBMODULES = ("augment", "backgrounds", "cli", "contact_sheet", "generator", "scene", "workers")


def __getattr__(name):
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
