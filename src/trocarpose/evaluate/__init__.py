"""Evaluation of detection and 5-DoF pose against BOP ground truth (``trocarpose eval``)."""
