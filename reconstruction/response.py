"""The projector's intensity response, and patterns pre-distorted so what it emits is linear.

A projector maps an input level x ∈ [0, 1] to emitted light roughly as x**γ (γ ≈ 2.2 for
sRGB-tuned devices). Phase-shifting decoders assume sinusoidal light; a sinusoid passed through
x**γ gains harmonics, which turn into a periodic phase error: flat surfaces come out wavy. Here
we measure the response from captures of uniform levels and invert it (Zhang & Huang 2007,
"Phase error compensation for a 3-D shape measurement system based on the phase-shifting
method", Opt. Eng. 46(6), use a measured LUT the same way).

Assumes the camera itself is linear over the range used (raw or linear-mode capture, no
auto-exposure); a camera's own gamma would be folded into the estimate.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import isotonic_regression, minimize_scalar

from reconstruction.errors import ReconstructionError


class ResponseError(ReconstructionError, ValueError):
    """Response estimation or correction got inconsistent input."""


@dataclass(frozen=True)
class ProjectorResponse:
    """Normalised projector response: emitted light (0 at input 0, 1 at full input) against
    input level.

    Attributes
    ----------
    levels : (K,) float64 ndarray
        Input levels in [0, 1], strictly increasing, first 0 and last 1.
    output : (K,) float64 ndarray
        Measured normalised response at `levels`, strictly increasing, first 0 and last 1
        (the monotone LUT).
    gamma : float
        Exponent of the best power-law fit ``output ≈ levels ** gamma``.
    model : {"lut", "gamma"}
        Which of the two `__call__` and `inverse` use.
    """

    levels: np.ndarray
    output: np.ndarray
    gamma: float
    model: str = "lut"

    def __post_init__(self) -> None:
        lv, out = np.asarray(self.levels, float), np.asarray(self.output, float)
        if lv.ndim != 1 or lv.shape != out.shape or lv.size < 2:
            raise ResponseError(f"response levels {lv.shape} and output {out.shape} must be equal 1-D "
                                "arrays of at least 2 values")
        if np.any(np.diff(lv) <= 0) or np.any(np.diff(out) <= 0):
            raise ResponseError("response levels and output must be strictly increasing")
        if self.model not in ("lut", "gamma"):
            raise ResponseError(f"response model {self.model!r}: expected 'lut' or 'gamma'")
        if not self.gamma > 0:
            raise ResponseError(f"response gamma must be > 0, got {self.gamma}")
        object.__setattr__(self, "levels", lv)
        object.__setattr__(self, "output", out)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Normalised emitted light for input levels `x` in [0, 1] (any shape)."""
        x = np.clip(np.asarray(x, float), 0.0, 1.0)
        if self.model == "gamma":
            return x ** self.gamma
        return np.interp(x, self.levels, self.output)

    def inverse(self, y: np.ndarray) -> np.ndarray:
        """Input levels in [0, 1] that emit normalised light `y` (any shape)."""
        y = np.clip(np.asarray(y, float), 0.0, 1.0)
        if self.model == "gamma":
            return y ** (1.0 / self.gamma)
        return np.interp(y, self.output, self.levels)


def estimate_response(levels: np.ndarray, captured: np.ndarray, max_level: float = 255.0,
                      min_contrast: float = 10.0, saturation: float | None = None,
                      model: str = "lut") -> ProjectorResponse:
    """Fit the projector's response from captures of uniform projected levels.

    Each pixel is normalised by its own captures at the lowest and highest level, which
    removes ambient light, projector black level, albedo and vignetting; the per-level median
    over pixels is then made monotone (isotonic regression) and a power law is fitted to it.

    Parameters
    ----------
    levels : (K,) array_like
        Projector input levels, in units where `max_level` is full input; must include 0 and
        `max_level`, in any order, without repeats.
    captured : (K, H, W) or (K, N) or (K,) array_like
        Camera intensities (linear camera) of a surface lit by each uniform level.
    max_level : float
        Full-scale input level (255 for 8-bit patterns).
    min_contrast : float
        Pixels whose full-minus-zero difference is below this (camera units) are ignored.
    saturation : float, optional
        Pixels reaching this value at any level are ignored; defaults to the dtype's maximum
        for integer captures and to no limit for floats.
    model : {"lut", "gamma"}
        Which form the returned response applies.

    Returns
    -------
    ProjectorResponse
    """
    lv = np.asarray(levels, float).ravel()
    cap = np.asarray(captured)
    if cap.shape[0] != lv.size:
        raise ResponseError(f"{lv.size} levels but {cap.shape[0]} captures")
    if lv.size < 3:
        raise ResponseError(f"need at least 3 levels (0, something between, {max_level:g}), got {lv.size}")
    if np.unique(lv).size != lv.size:
        raise ResponseError("levels must not repeat")
    if not (np.isclose(lv.min(), 0.0) and np.isclose(lv.max(), max_level)):
        raise ResponseError(f"levels must include 0 and max_level={max_level:g}, got range "
                            f"[{lv.min():g}, {lv.max():g}]")
    if saturation is None and np.issubdtype(cap.dtype, np.integer):
        saturation = float(np.iinfo(cap.dtype).max)
    order = np.argsort(lv)
    lv = lv[order] / max_level
    cap = cap[order].reshape(lv.size, -1).astype(np.float64)
    lo, hi = cap[0], cap[-1]
    valid = (hi - lo) >= min_contrast
    if saturation is not None:
        valid &= cap.max(axis=0) < saturation
    if not valid.any():
        raise ResponseError(f"no pixel has contrast >= {min_contrast:g} without saturating; "
                            "raise the exposure or lower min_contrast")
    norm = (cap[:, valid] - lo[valid]) / (hi[valid] - lo[valid])
    measured = np.median(norm, axis=1)
    mono = isotonic_regression(measured).x
    # The LUT must be invertible: lift ties by a negligible ramp, pin the ends to 0 and 1.
    mono = np.clip((mono - mono[0]) / (mono[-1] - mono[0]), 0.0, 1.0) + 1e-9 * np.arange(lv.size)
    mono = (mono - mono[0]) / (mono[-1] - mono[0])
    gamma = _fit_gamma(lv, measured)
    return ProjectorResponse(lv, mono, gamma, model)


def _fit_gamma(x: np.ndarray, y: np.ndarray) -> float:
    """Least-squares exponent of y ≈ x**γ over the interior levels (x in (0, 1))."""
    inner = (x > 0) & (x < 1)
    xi, yi = x[inner], y[inner]
    res = minimize_scalar(lambda g: float(np.sum((xi ** g - yi) ** 2)), bounds=(0.1, 10.0),
                          method="bounded", options={"xatol": 1e-6})
    return float(res.x)


def correct_pattern(image: np.ndarray, response: ProjectorResponse, max_level: float = 255.0) -> np.ndarray:
    """Pre-distort a pattern so that the light the projector emits is linear in it.

    Parameters
    ----------
    image : (H, W) or (H, W, C) ndarray
        Desired emitted intensities: uint8 / uint16 in [0, max_level], or float in [0, 1].
    response : ProjectorResponse
        The projector's measured response.
    max_level : float
        Full-scale level of integer images.

    Returns
    -------
    ndarray
        Same shape and dtype; integer images are rounded to the nearest level.
    """
    img = np.asarray(image)
    if img.dtype == np.uint8 and max_level == 255.0:
        table = np.round(255.0 * response.inverse(np.arange(256) / 255.0)).astype(np.uint8)
        return cv2.LUT(img, table)
    if np.issubdtype(img.dtype, np.integer):
        out = np.round(max_level * response.inverse(img / max_level))
        return out.astype(img.dtype)
    if np.issubdtype(img.dtype, np.floating):
        return response.inverse(img).astype(img.dtype)
    raise ResponseError(f"pattern dtype {img.dtype} not supported (integer or float)")
