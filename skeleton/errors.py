"""The skeleton package's exception hierarchy.

Every error says what was wrong with which input, in one line a CLI can print:
``point cloud: 3 of 20000 points are NaN or infinite (first at index 17)``.
"""
from __future__ import annotations


class SkeletonError(Exception):
    """Root of every error raised by `skeleton`."""


class InputError(SkeletonError, ValueError):
    """The input (point cloud, parameter) is unusable; the message names what and where."""


class FormatError(SkeletonError, ValueError):
    """A skeleton file is not valid ``scanrig.skeleton/v1``; the message names the field."""


class ComponentsError(InputError):
    """The cloud falls apart into several connected components and the caller asked for one.

    Attributes
    ----------
    sizes : list of int
        Number of points of each component, largest first.
    """

    def __init__(self, sizes: list[int]) -> None:
        self.sizes = sizes
        super().__init__(
            f"point cloud: {len(sizes)} disconnected components of {sizes[:10]} points "
            f"(pass components='largest' or 'all')")


class ContractionError(SkeletonError):
    """Laplacian contraction failed (singular system, non-finite positions)."""
