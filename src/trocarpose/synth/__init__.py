"""Synthetic trocar datasets: random scenes, procedural backgrounds, camera effects, BOP/COCO output.

Entry points: :func:`generate` with a :class:`SynthConfig` (what ``trocarpose synth`` runs),
:class:`ImageSynthesizer` for one image at a time, :func:`make_contact_sheet` to look at a dataset.
"""

from .contact_sheet import make_contact_sheet
from .generator import ImageSynthesizer, SynthConfig, SynthReport, generate

__all__ = ["ImageSynthesizer", "SynthConfig", "SynthReport", "generate", "make_contact_sheet"]
