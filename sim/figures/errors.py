"""Errors of the procedural figures."""
from __future__ import annotations


class FigureError(ValueError):
    """A figure cannot be built as asked; the message names the body, pose, joint or setting."""
