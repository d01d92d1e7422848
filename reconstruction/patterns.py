"""Structured-light patterns: Gray code plus N-step phase shift, and OpenCV's Gray-code layout.

Coordinates follow OpenCV: projector pixel column ``x`` has its centre at ``u = x``, so pixel
``x`` covers ``[x - 0.5, x + 0.5)``.

The scanrig pattern set (`PatternSet`) codes each axis with

- ``gray_bits`` Gray-code bits (each shown with its inverse), most significant first. Projector
  column ``x`` gets the codeword ``k = x // period_px``, coded as ``gray(k) = k ^ (k >> 1)``;
- ``phase_steps`` sinusoids ``I_n(x) = 1/2 + 1/2 cos(phi(x) - 2 pi n / N)`` with
  ``phi(x) = 2 pi (x + 0.5) / period_px``: one phase period per Gray codeword, the phase
  wrapping exactly where the codeword changes, so the codeword counts the periods;
- optionally one extra, finer Gray bit (the least significant bit of the Gray code of
  ``x // (period_px / 2)``), whose stripes are one period wide and centred on the codeword
  boundaries. This is the complementary Gray code of Zhang et al. that lets the decoder repair
  the period-count errors at codeword boundaries (see `reconstruction.decode`).

Frames come in the order: white, black, then for columns and then rows: the Gray pairs
(pattern, inverse) coarsest first, the extra pair, the phase steps.

References
----------
Q. Zhang, X. Su, L. Xiang, X. Sun, "3-D shape measurement based on complementary Gray-code
light", Optics and Lasers in Engineering 50(4), 2012, 574-579.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from reconstruction.errors import PatternError


def gray_code(k: np.ndarray) -> np.ndarray:
    """Reflected binary Gray code of non-negative integers `k` (any integer dtype)."""
    k = np.asarray(k)
    return k ^ (k >> 1)


def gray_bit_planes(k: np.ndarray, n_bits: int) -> np.ndarray:
    """Gray-code bits of integers `k`, shape (n_bits,) + k.shape, uint8 0/1, most significant
    bit first."""
    g = gray_code(np.asarray(k, dtype=np.int64))
    shifts = np.arange(n_bits - 1, -1, -1).reshape((n_bits,) + (1,) * g.ndim)
    return ((g[None] >> shifts) & 1).astype(np.uint8)


def _bits_for(count: int) -> int:
    """Number of bits that count `count` distinct codewords (at least 1)."""
    return max(1, (count - 1).bit_length())


@dataclass(frozen=True)
class AxisLayout:
    """Where one axis' frames sit in a stack.

    Attributes
    ----------
    size : int
        Projector pixels along this axis (width for columns, height for rows).
    period_px : int
        Projector pixels per Gray codeword (= per phase period); 1 for a pure Gray code.
    gray : tuple of (int, int)
        (pattern, inverse) frame indices, most significant bit first.
    extra : (int, int) or None
        (pattern, inverse) of the complementary finer bit, if any.
    phase : tuple of int
        Frame indices of the phase steps, step n shifted by 2 pi n / N; empty for none.
    """

    size: int
    period_px: int
    gray: tuple[tuple[int, int], ...]
    extra: tuple[int, int] | None
    phase: tuple[int, ...]


@dataclass(frozen=True)
class FrameLayout:
    """Roles of the frames of one stack: which index holds which pattern.

    Attributes
    ----------
    kind : str
        ``"scanrig"`` or ``"opencv-graycode"``.
    n_frames : int
    white, black : int
        Indices of the full-on and full-off frames.
    col, row : AxisLayout
    names : tuple of str
        One name per frame (also the stem of its PNG file in a stack directory).
    """

    kind: str
    n_frames: int
    white: int
    black: int
    col: AxisLayout
    row: AxisLayout
    names: tuple[str, ...]


class PatternSet(BaseModel):
    """Which patterns a scan shows; serialisable to JSON.

    Attributes
    ----------
    width, height : int
        Projector resolution in pixels.
    period_px : int
        Phase period in projector pixels, equal to the width of one Gray codeword, so the
        Gray code counts whole periods. Even, so the complementary bit's stripes (one period
        wide, offset by half a period) fall on whole pixels.
    phase_steps : int
        N of the N-step phase shift (N >= 4), applied to both axes.
    complementary : bool
        Add the extra finer Gray bit per axis that the decoder uses to correct period-count
        errors at codeword boundaries. Without it the decoder falls back to a median test.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    format: str = Field("scanrig.patterns/v1", pattern=r"^scanrig\.patterns/v1$")
    width: int = Field(ge=8, le=16384)
    height: int = Field(ge=8, le=16384)
    period_px: int = Field(16, ge=4, le=4096)
    phase_steps: int = Field(4, ge=4, le=64)
    complementary: bool = True

    @model_validator(mode="after")
    def _check(self) -> "PatternSet":
        if self.period_px % 2:
            raise ValueError(f"period_px={self.period_px} must be even (the complementary bit "
                             "is offset by half a period)")
        if self.period_px > min(self.width, self.height):
            raise ValueError(f"period_px={self.period_px} exceeds the projector's smaller side "
                             f"({min(self.width, self.height)} px)")
        return self

    @property
    def col_gray_bits(self) -> int:
        """Gray bits that count the column periods: ceil(log2(ceil(width / period)))."""
        return _bits_for(-(-self.width // self.period_px))

    @property
    def row_gray_bits(self) -> int:
        """Gray bits that count the row periods: ceil(log2(ceil(height / period)))."""
        return _bits_for(-(-self.height // self.period_px))

    def layout(self) -> FrameLayout:
        """Frame indices by role (see the module docstring for the order)."""
        names: list[str] = ["white", "black"]

        def axis(prefix: str, size: int, bits: int) -> AxisLayout:
            gray = []
            for b in range(bits):
                gray.append((len(names), len(names) + 1))
                names.extend([f"{prefix}_gray{b:02d}", f"{prefix}_gray{b:02d}_inv"])
            extra = None
            if self.complementary:
                extra = (len(names), len(names) + 1)
                names.extend([f"{prefix}_gray_extra", f"{prefix}_gray_extra_inv"])
            phase = tuple(range(len(names), len(names) + self.phase_steps))
            names.extend(f"{prefix}_phase{n:02d}" for n in range(self.phase_steps))
            return AxisLayout(size, self.period_px, tuple(gray), extra, phase)

        col = axis("col", self.width, self.col_gray_bits)
        row = axis("row", self.height, self.row_gray_bits)
        return FrameLayout("scanrig", len(names), 0, 1, col, row, tuple(names))

    def to_json(self) -> str:
        return self.model_dump_json(indent=2)

    @classmethod
    def from_json(cls, text: str) -> "PatternSet":
        try:
            return cls.model_validate_json(text)
        except ValidationError as e:
            raise PatternError(f"invalid pattern set: {e}") from None

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> "PatternSet":
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as e:
            raise PatternError(f"{path}: cannot read pattern set: {e}") from None
        try:
            return cls.from_json(text)
        except PatternError as e:
            raise PatternError(f"{path}: {e}") from None


def _phase_profile(size: int, period: int, steps: int) -> np.ndarray:
    """(steps, size) uint8 sinusoids 1/2 + 1/2 cos(2 pi (x + 0.5) / period - 2 pi n / steps)."""
    x = np.arange(size, dtype=np.float64)
    n = np.arange(steps, dtype=np.float64)[:, None]
    phi = 2.0 * np.pi * (x + 0.5) / period
    values = 127.5 + 127.5 * np.cos(phi[None, :] - 2.0 * np.pi * n / steps)
    return np.clip(np.rint(values), 0, 255).astype(np.uint8)


def generate(ps: "PatternSet | OpenCVGrayCodeSet") -> tuple[np.ndarray, list[str]]:
    """Render every frame of a pattern set.

    Parameters
    ----------
    ps : PatternSet or OpenCVGrayCodeSet
        (the latter is `generate_opencv_graycode`)

    Returns
    -------
    frames : (M, height, width) uint8
        0 or 255 for Gray, white and black frames; rounded sinusoids for phase frames.
    names : list of str
        ``ps.layout().names``: one name per frame.
    """
    if isinstance(ps, OpenCVGrayCodeSet):
        return generate_opencv_graycode(ps.width, ps.height)
    if not isinstance(ps, PatternSet):
        raise PatternError(f"generate needs a PatternSet or OpenCVGrayCodeSet, got {type(ps).__name__}")
    lay = ps.layout()
    W, H = ps.width, ps.height
    frames = np.empty((lay.n_frames, H, W), np.uint8)
    frames[lay.white] = 255
    frames[lay.black] = 0
    for ax, size, along_cols in ((lay.col, W, True), (lay.row, H, False)):
        def put(index: int, profile: np.ndarray) -> None:
            frames[index] = profile[None, :] if along_cols else profile[:, None]

        stripes = gray_bit_planes(np.arange(size) // ps.period_px, len(ax.gray)) * np.uint8(255)
        for (p, q), s in zip(ax.gray, stripes):
            put(p, s)
            put(q, 255 - s)
        if ax.extra is not None:
            half = ps.period_px // 2
            s = gray_bit_planes(np.arange(size) // half, len(ax.gray) + 1)[-1] * np.uint8(255)
            put(ax.extra[0], s)
            put(ax.extra[1], 255 - s)
        for index, profile in zip(ax.phase, _phase_profile(size, ps.period_px, ps.phase_steps)):
            put(index, profile)
    return frames, list(lay.names)


def opencv_graycode_layout(width: int, height: int) -> FrameLayout:
    """The frame layout of OpenCV's ``structured_light.GrayCodePattern`` stacks.

    ``GrayCodePattern.create(width, height).generate()`` gives, for ceil(log2 width) column
    bits and then ceil(log2 height) row bits, most significant first, each bit as a
    (pattern, inverse) pair, pixel ``x`` lit in bit b's pattern when bit b of ``gray(x)`` is 1;
    a stack then appends the white and the black frame (``getImagesForShadowMasks``).

    Returns
    -------
    FrameLayout
        With ``period_px = 1`` and no phase frames.
    """
    if width < 2 or height < 2:
        raise PatternError(f"OpenCV Gray-code layout needs a projector of at least 2x2 pixels, "
                           f"got {width}x{height}")
    nc, nr = _bits_for(width), _bits_for(height)
    names = []
    col = AxisLayout(width, 1, tuple((2 * b, 2 * b + 1) for b in range(nc)), None, ())
    names += [n for b in range(nc) for n in (f"col_gray{b:02d}", f"col_gray{b:02d}_inv")]
    row = AxisLayout(height, 1, tuple((2 * (nc + b), 2 * (nc + b) + 1) for b in range(nr)), None, ())
    names += [n for b in range(nr) for n in (f"row_gray{b:02d}", f"row_gray{b:02d}_inv")]
    names += ["white", "black"]
    return FrameLayout("opencv-graycode", len(names), len(names) - 2, len(names) - 1, col, row,
                       tuple(names))


def generate_opencv_graycode(width: int, height: int) -> tuple[np.ndarray, list[str]]:
    """Frames of `opencv_graycode_layout`: OpenCV's Gray-code patterns, then white, black.

    Returns
    -------
    frames : (2 (ceil(log2 W) + ceil(log2 H)) + 2, height, width) uint8, values 0 or 255
    names : list of str
    """
    lay = opencv_graycode_layout(width, height)
    frames = np.empty((lay.n_frames, height, width), np.uint8)
    for ax, size, along_cols in ((lay.col, width, True), (lay.row, height, False)):
        stripes = gray_bit_planes(np.arange(size), len(ax.gray)) * np.uint8(255)
        for (p, q), s in zip(ax.gray, stripes):
            frames[p] = s[None, :] if along_cols else s[:, None]
            frames[q] = 255 - frames[p]
    frames[lay.white] = 255
    frames[lay.black] = 0
    return frames, list(lay.names)


class OpenCVGrayCodeSet(BaseModel):
    """Serialisable description of an OpenCV ``GrayCodePattern`` stack (plus white, black),
    the counterpart of `PatternSet` for stacks in `opencv_graycode_layout`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    format: str = Field("scanrig.opencv-graycode/v1", pattern=r"^scanrig\.opencv-graycode/v1$")
    width: int = Field(ge=2, le=16384)
    height: int = Field(ge=2, le=16384)

    def layout(self) -> FrameLayout:
        return opencv_graycode_layout(self.width, self.height)

    def to_json(self) -> str:
        return self.model_dump_json(indent=2)
