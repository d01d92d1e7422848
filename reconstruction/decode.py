"""Decoding of structured-light stacks into camera pixel -> projector pixel correspondences.

Two decoders, both vectorised over pixels:

- `decode` for the scanrig pattern set (`reconstruction.patterns.PatternSet`): Gray code plus
  N-step phase shift, sub-pixel. The wrapped phase comes from the N-step formula
  ``phi = atan2(sum I_n sin d_n, sum I_n cos d_n)``; the Gray code counts the periods. At a
  codeword boundary the Gray bit that changes there is unreliable (blur, noise), and a period
  count that is off by one there moves the point by a whole period. The complementary Gray code
  (Zhang et al. 2012) repairs this: ``k1`` is decoded from the ordinary bits, ``k2`` from
  those plus the extra bit (whose stripes are centred on the codeword boundaries, so it is
  reliable exactly there), and the wrapped phase picks: ``k2`` for ``phi < pi/2``,
  ``k1`` for ``pi/2 <= phi < 3 pi/2``, ``k2 - 1`` for ``phi >= 3 pi/2``.
- `decode_opencv_graycode` for OpenCV ``GrayCodePattern`` stacks, whole pixels, with the
  thresholds of OpenCV's ``getProjPixel`` and shadow masks.

Thresholds are in grey levels of the stack's dtype (8-bit defaults; scale them for 16-bit).

References
----------
Q. Zhang, X. Su, L. Xiang, X. Sun, "3-D shape measurement based on complementary Gray-code
light", Optics and Lasers in Engineering 50(4), 2012, 574-579.
C. Zuo, L. Huang, M. Zhang, Q. Chen, A. Asundi, "Temporal phase unwrapping algorithms for
fringe projection profilometry: a comparative review", Optics and Lasers in Engineering 85,
2016, 84-103.
"""
from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from reconstruction.errors import DecodeError
from reconstruction.patterns import (AxisLayout, FrameLayout, OpenCVGrayCodeSet, PatternSet,
                                     opencv_graycode_layout)
from reconstruction.stack import CaptureStack


@dataclass
class Correspondence:
    """Per camera pixel: the projector pixel it sees.

    Attributes
    ----------
    u, v : (H, W) float32
        Projector column and row in projector pixels (OpenCV convention: pixel centres at
        integers), NaN where `mask` is False.
    mask : (H, W) bool
        True where the pixel was decoded.
    quality : (H, W) float32
        Decoder confidence in grey levels: the smaller phase modulation amplitude of the two
        axes for `decode`, the smallest |pattern - inverse| over the bits for
        `decode_opencv_graycode`; 0 where `mask` is False.
    proj_size : (int, int)
        Projector (width, height) the coordinates refer to.
    """

    u: np.ndarray
    v: np.ndarray
    mask: np.ndarray
    quality: np.ndarray
    proj_size: tuple[int, int]

    def __post_init__(self) -> None:
        shape = np.shape(self.mask)
        for name in ("u", "v", "quality"):
            if np.shape(getattr(self, name)) != shape:
                raise DecodeError(f"Correspondence.{name} has shape {np.shape(getattr(self, name))}, "
                                  f"mask has {shape}")
        if len(shape) != 2:
            raise DecodeError(f"Correspondence arrays must be 2-D (H, W), got shape {shape}")
        self.u = np.asarray(self.u, np.float32)
        self.v = np.asarray(self.v, np.float32)
        self.mask = np.asarray(self.mask, bool)
        self.quality = np.asarray(self.quality, np.float32)
        self.proj_size = (int(self.proj_size[0]), int(self.proj_size[1]))

    @property
    def shape(self) -> tuple[int, int]:
        """Camera (height, width)."""
        return self.mask.shape

    def save(self, path: str | Path) -> None:
        """Write a compressed .npz with arrays u, v, mask, quality, proj_size."""
        np.savez_compressed(path, u=self.u, v=self.v, mask=self.mask, quality=self.quality,
                            proj_size=np.array(self.proj_size, np.int64))

    @classmethod
    def load(cls, path: str | Path) -> "Correspondence":
        path = Path(path)
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise DecodeError(f"{path}: cannot read correspondence: {e}") from None
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise DecodeError(f"{path}: not a correspondence file (a single array, not an .npz)")
        with z:
            arrays = {k: z[k] for k in z.files}
        missing = {"u", "v", "mask", "quality", "proj_size"} - set(arrays)
        if missing:
            raise DecodeError(f"{path}: not a correspondence file, missing {sorted(missing)}")
        return cls(arrays["u"], arrays["v"], arrays["mask"], arrays["quality"],
                   tuple(arrays["proj_size"].tolist()))


def _check_stack(stack: np.ndarray, layout: FrameLayout) -> np.ndarray:
    stack = np.asarray(stack)
    if stack.ndim != 3:
        raise DecodeError(f"stack must be (frames, height, width), got shape {stack.shape}")
    if stack.shape[0] != layout.n_frames:
        raise DecodeError(f"stack has {stack.shape[0]} frames, the {layout.kind} layout for a "
                          f"{layout.col.size}x{layout.row.size} projector has {layout.n_frames}")
    if not (np.issubdtype(stack.dtype, np.integer) or np.issubdtype(stack.dtype, np.floating)):
        raise DecodeError(f"stack dtype {stack.dtype} is not numeric")
    return stack


def _signed(frame: np.ndarray) -> np.ndarray:
    """A frame in a type where differences do not wrap."""
    if frame.dtype == np.uint8:
        return frame.astype(np.int16)
    if np.issubdtype(frame.dtype, np.integer):
        return frame.astype(np.int32)
    return frame.astype(np.float32, copy=False)


_CV_ABSDIFF_TYPES = (np.uint8, np.uint16, np.int16, np.float32)


def _absdiff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| without wrap-around; OpenCV's multithreaded kernel where the dtype allows."""
    if a.dtype in _CV_ABSDIFF_TYPES and a.flags.c_contiguous and b.flags.c_contiguous:
        return cv2.absdiff(a, b)
    return np.abs(_signed(a) - _signed(b))


def _gray_decode(stack: np.ndarray, pairs: tuple[tuple[int, int], ...], threshold: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Binary value of a Gray code read from (pattern, inverse) pairs.

    Returns
    -------
    code : (H, W) int32
        Decimal value; bit = 1 where pattern > inverse (as OpenCV).
    uncertain : (H, W) uint8
        How many bits had |pattern - inverse| < threshold.
    min_contrast : (H, W) float32
        Smallest |pattern - inverse| over the bits, grey levels.
    """
    shape = stack.shape[1:]
    code = np.zeros(shape, np.int32)
    binary_bit = np.zeros(shape, bool)
    uncertain = np.zeros(shape, np.uint8)
    min_contrast = None
    for p, q in pairs:
        # Binary bits are the running XOR of the Gray bits, most significant first.
        binary_bit ^= stack[p] > stack[q]
        np.left_shift(code, 1, out=code)
        code |= binary_bit
        ad = _absdiff(stack[p], stack[q])
        uncertain += ad < threshold
        min_contrast = ad if min_contrast is None else np.minimum(min_contrast, ad)
    return code, uncertain, min_contrast.astype(np.float32)


def _wrapped_phase(stack: np.ndarray, indices: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """N-step phase: phi in [0, 2 pi) and modulation amplitude B (grey levels), float32."""
    n = len(indices)
    s = np.zeros(stack.shape[1:], np.float32)
    c = np.zeros(stack.shape[1:], np.float32)
    for i, index in enumerate(indices):
        f = stack[index].astype(np.float32)
        delta = 2.0 * np.pi * i / n
        for acc, weight in ((s, np.sin(delta)), (c, np.cos(delta))):
            if abs(weight) > 1e-9:  # 4-step: half the weights are exactly 0
                cv2.scaleAdd(f, float(weight), acc, dst=acc)
    phi = cv2.phase(c, s)  # atan2(s, c) in [0, 2 pi)
    return phi, _amplitude(s, c) * np.float32(2.0 / n)


def _amplitude(s: np.ndarray, c: np.ndarray) -> np.ndarray:
    """sqrt(s² + c²), float32, the same to the bit wherever `s` and `c` lie in memory.

    Not ``cv2.magnitude``: its vector loop fuses the multiply-add and its scalar loop does
    not, and which pixels take which depends on the arrays' addresses. The same stack
    decoded twice in one process gave qualities 1 ulp apart on 0.3-0.6 % of the pixels
    (394-805 of 130k on a quick-demo view), and the merge weighs points by quality, so two
    merges of one session differed by 1e-8 mm. numpy rounds each product and sum alike."""
    return np.sqrt(s * s + c * c)


def _decode_phase_axis(stack: np.ndarray, ax: AxisLayout, min_contrast: float
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One axis of the scanrig set: (coordinate float32, valid bool, modulation float32)."""
    phi, modulation = _wrapped_phase(stack, ax.phase)
    k1, uncertain, _ = _gray_decode(stack, ax.gray, min_contrast)
    low = phi < np.float32(np.pi / 2)
    high = phi >= np.float32(3 * np.pi / 2)
    near_boundary = low | high
    if ax.extra is not None:
        p, q = ax.extra
        # k2 = ((k1 << 1 | b) + 1) >> 1 = k1 + b, with b the extra bit in binary.
        b = (stack[p] > stack[q]) ^ (k1 & 1).astype(bool)
        correction = b.astype(np.int8)
        correction[high] -= 1
        correction[~near_boundary] = 0
        # Near a boundary one ordinary bit may be ambiguous (the one that changes there) but
        # the extra bit must be clear; mid-codeword the ordinary bits must all be clear.
        extra_clear = _absdiff(stack[p], stack[q]) >= min_contrast
        confident = np.where(near_boundary, (uncertain <= 1) & extra_clear, uncertain == 0)
    else:
        # Without the extra bit, a wrong period count is a one-period spike along the
        # codeword boundaries; the 5x5 median of the unwrapped phase corrects it.
        periods = phi * np.float32(1 / (2 * np.pi)) + k1.astype(np.float32)
        correction = np.rint(cv2.medianBlur(periods, 5) - periods).astype(np.int8)
        confident = np.where(near_boundary, uncertain <= 1, uncertain == 0)
    # Position inside codeword k1, in periods; the boundary correction may move it by at
    # most a quarter period outside [0, 1) (always so for the complementary rule, a real
    # check on the median fallback).
    offset = phi * np.float32(1 / (2 * np.pi)) + correction
    coord = (offset + k1) * np.float32(ax.period_px) - np.float32(0.5)
    valid = confident & (offset >= -0.25) & (offset < 1.25)
    valid &= (coord >= -0.5) & (coord < ax.size - 0.5)
    return coord, valid, modulation


def decode(stack: np.ndarray, ps: PatternSet, *, min_contrast: float = 5.0,
           shadow_thresh: float = 20.0, min_modulation: float = 5.0) -> Correspondence:
    """Decode a scanrig Gray-code + phase-shift stack to sub-pixel projector coordinates.

    Parameters
    ----------
    stack : (M, H, W) uint8, uint16 or float
        Camera frames in the order of ``ps.layout()``.
    ps : PatternSet
    min_contrast : float
        A Gray bit with |pattern - inverse| below this (grey levels) is ambiguous; a pixel is
        rejected when a bit its period count depends on is ambiguous (see the module
        docstring: near a codeword boundary one ordinary bit may be).
    shadow_thresh : float
        Pixels with white - black below this (grey levels) are in shadow and rejected.
    min_modulation : float
        Pixels whose phase modulation amplitude is below this on either axis are rejected.

    Returns
    -------
    Correspondence
        Sub-pixel u, v; quality = min of the two axes' modulation amplitudes.
    """
    if not isinstance(ps, PatternSet):
        raise DecodeError(f"decode needs a PatternSet, got {type(ps).__name__}")
    layout = ps.layout()
    stack = _check_stack(stack, layout)
    lit = (_signed(stack[layout.white]) - _signed(stack[layout.black])) >= shadow_thresh
    u, valid_u, mod_u = _decode_phase_axis(stack, layout.col, min_contrast)
    v, valid_v, mod_v = _decode_phase_axis(stack, layout.row, min_contrast)
    quality = np.minimum(mod_u, mod_v)
    mask = lit & valid_u & valid_v & (quality >= min_modulation)
    return _masked(u, v, mask, quality, (ps.width, ps.height))


def decode_opencv_graycode(stack: np.ndarray, proj_w: int, proj_h: int, white_thresh: float = 5,
                           black_thresh: float = 40) -> Correspondence:
    """Decode an OpenCV ``GrayCodePattern`` stack (see `opencv_graycode_layout`), whole pixels.

    Same decisions as OpenCV's ``GrayCodePattern::getProjPixel`` plus its shadow mask, for
    every pixel at once: bit = 1 where pattern > inverse; a pixel is rejected when any bit has
    |pattern - inverse| < `white_thresh`, when |white - black| <= `black_thresh`, or when the
    decoded column/row is outside the projector.

    Parameters
    ----------
    stack : (2 (ceil(log2 proj_w) + ceil(log2 proj_h)) + 2, H, W) integer or float
        The pattern/inverse pairs, columns then rows, then white, then black.
    proj_w, proj_h : int
        Projector resolution.

    Returns
    -------
    Correspondence
        Integer-valued u, v (float32); quality = smallest |pattern - inverse| over all bits.
    """
    layout = opencv_graycode_layout(proj_w, proj_h)
    stack = _check_stack(stack, layout)
    x, bad_x, con_x = _gray_decode(stack, layout.col.gray, white_thresh)
    y, bad_y, con_y = _gray_decode(stack, layout.row.gray, white_thresh)
    lit = _absdiff(stack[layout.white], stack[layout.black]) > black_thresh
    mask = lit & (bad_x == 0) & (bad_y == 0) & (x < proj_w) & (y < proj_h)
    return _masked(x.astype(np.float32), y.astype(np.float32), mask, np.minimum(con_x, con_y),
                   (proj_w, proj_h))


def decode_capture(capture: CaptureStack) -> Correspondence:
    """Decode a loaded stack with the decoder its patterns call for, default thresholds.

    The 8-bit default thresholds are scaled to the frames' range: ``meta["bit_depth"]`` when
    the stack records it (a 12-bit camera in uint16 frames), else the dtype's full range.
    """
    frames = capture.frames
    if "bit_depth" in capture.meta:
        bits = int(capture.meta["bit_depth"])
    elif np.issubdtype(frames.dtype, np.integer):
        bits = np.iinfo(frames.dtype).bits
    else:
        raise DecodeError(f"stack frames of dtype {frames.dtype} need meta['bit_depth']")
    scale = ((1 << bits) - 1) / 255.0
    pat = capture.patterns
    if isinstance(pat, PatternSet):
        return decode(frames, pat, min_contrast=5.0 * scale, shadow_thresh=20.0 * scale,
                      min_modulation=5.0 * scale)
    if isinstance(pat, OpenCVGrayCodeSet):
        return decode_opencv_graycode(frames, pat.width, pat.height, white_thresh=5 * scale,
                                      black_thresh=40 * scale)
    raise DecodeError(f"no decoder for patterns of type {type(pat).__name__}")


def _masked(u: np.ndarray, v: np.ndarray, mask: np.ndarray, quality: np.ndarray,
            proj_size: tuple[int, int]) -> Correspondence:
    u[~mask] = np.nan
    v[~mask] = np.nan
    quality = np.where(mask, quality, np.float32(0)).astype(np.float32)
    return Correspondence(u, v, mask, quality, proj_size)


def save_previews(corr: Correspondence, out_dir: str | Path) -> dict[str, Path]:
    """Write PNG previews of a correspondence: u.png, v.png (turbo colour map over the
    projector's range, black where invalid), mask.png (white = decoded), quality.png.

    Returns
    -------
    dict of name -> path written
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    w, h = corr.proj_size
    images = {}
    for name, values, top in (("u", corr.u, w - 1), ("v", corr.v, h - 1),
                              ("quality", corr.quality, float(np.max(corr.quality, initial=1.0)))):
        scaled = np.clip(np.nan_to_num(values, nan=0.0) * (255.0 / max(top, 1e-6)), 0, 255)
        colour = cv2.applyColorMap(scaled.astype(np.uint8), cv2.COLORMAP_TURBO)
        colour[~corr.mask] = 0
        images[name] = colour
    images["mask"] = corr.mask.astype(np.uint8) * 255
    paths = {}
    for name, image in images.items():
        path = out / f"{name}.png"
        if not cv2.imwrite(str(path), image):
            raise DecodeError(f"{path}: could not write preview")
        paths[name] = path
    return paths
