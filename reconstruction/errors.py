"""The reconstruction package's exception hierarchy.

Every error says what input was wrong and where (which frame, which field, which file), so the
CLI can print one line and the API can answer 4xx with it.
"""
from __future__ import annotations


class ReconstructionError(Exception):
    """Root of every error raised by `reconstruction`."""


class PatternError(ReconstructionError, ValueError):
    """A pattern set or frame layout is invalid (bad resolution, period, step count)."""


class StackError(ReconstructionError, ValueError):
    """A capture stack does not match its pattern layout, or its files are missing/corrupt."""


class DecodeError(ReconstructionError, ValueError):
    """Decoding was asked for with inconsistent inputs (shape, dtype, thresholds)."""


class TriangulationError(ReconstructionError, ValueError):
    """Triangulation inputs are inconsistent (shapes, models, transform)."""
