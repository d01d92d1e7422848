"""High dynamic range structured light: projector weight maps, and multi-exposure fusion.

Projector weight maps (the paper's method): surfaces of high
reflectance get less projector light, so that every camera pixel sees its surface just below
saturation with as much light as it can take. A pass of the ordinary pattern stack gives the
camera -> projector correspondence (Gray codes compared with their inverses decode even where
the camera saturates; the clipped sinusoids still place a pixel within about a pixel); a few
uniform frames at reduced light give each pixel's signal at full light, also where full light
saturates it. The signals are moved into projector space through the correspondence (each
camera pixel splatted onto the four projector pixels around its (u, v), the brightest kept per
projector pixel), holes are filled by dilation, and the weight of a projector pixel is

    w = clip(target / signal_at_full_light, w_min, 1),

widened by a small erosion (the brightest neighbour wins, so a correspondence error of a pixel
or two does not saturate anything) and blurred a little. Every pattern is then multiplied by
w in linear light: with a measured projector response (`reconstruction.response`) the product
is mapped through its inverse, so a black pixel stays at the projector's black level and the
weighted light is ``black + (1 - black) * w * p``. Camera pixels still saturated under the
weighted white get their weight cut and the map is remeasured, a frame per iteration.

Decoding a weighted stack needs nothing new: a Gray bit compares a pattern with its inverse,
both scaled by the same w; a phase-shifted sinusoid times a w that is constant over the
camera pixel's footprint keeps its phase.

Multi-exposure fusion (the conventional alternative): the whole stack at several exposures;
per camera pixel, the longest exposure at which no frame saturates (``"longest"``), or the
maximum-likelihood radiance under shot noise over all unsaturated exposures, total signal over
total time (``"weighted"``), in the digital numbers of the longest exposure.

References
----------
The paper, Section 3 (its SMISS scanner, [Kovačovský 2012]: "the intensity of projector
lighting is weighted per pixel, so that surfaces with higher reflectance receive less
illumination").
P. Debevec, J. Malik, "Recovering high dynamic range radiance maps from photographs",
SIGGRAPH 1997 (exposure fusion).
S. Zhang, S.-T. Yau, "High dynamic range scanning technique", Optical Engineering 48(3), 2009
(multi-exposure fringe projection).
"""
from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from reconstruction.decode import Correspondence
from reconstruction.errors import ReconstructionError
from reconstruction.response import ProjectorResponse


class HDRError(ReconstructionError, ValueError):
    """HDR inputs are inconsistent (shapes, levels, exposures, weights)."""


@dataclass
class WeightMap:
    """Per projector pixel light weights of one viewpoint, and how they were measured.

    Attributes
    ----------
    weights : (H_p, W_p) float32
        Linear-light factor in [w_min, 1] for every projector pixel.
    target_dn : float
        Camera level (digital numbers) the brightest surface was brought to.
    w_min : float
    iterations : int
        Verification frames (weighted white) captured.
    extra_frames : int
        Frames the weight map needed beyond the correspondence pass: uniform levels plus
        verification frames.
    saturated_fraction : list of float
        Fraction of decoded camera pixels still saturated after each verification frame.
    """

    weights: np.ndarray
    target_dn: float
    w_min: float
    iterations: int = 0
    extra_frames: int = 0
    saturated_fraction: list[float] = field(default_factory=list)

    def save(self, path: str | Path) -> None:
        """Compressed .npz: ``weights`` plus the other fields as JSON in ``info``."""
        info = {"target_dn": self.target_dn, "w_min": self.w_min, "iterations": self.iterations,
                "extra_frames": self.extra_frames, "saturated_fraction": self.saturated_fraction}
        np.savez_compressed(path, weights=self.weights.astype(np.float32),
                            info=np.array(json.dumps(info)))

    @classmethod
    def load(cls, path: str | Path) -> "WeightMap":
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                weights, info = z["weights"], json.loads(str(z["info"]))
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
            raise HDRError(f"{path}: cannot read weight map: {e}") from None
        return cls(weights.astype(np.float32), float(info["target_dn"]), float(info["w_min"]),
                   int(info["iterations"]), int(info["extra_frames"]),
                   [float(x) for x in info["saturated_fraction"]])


def full_light_signal(white: np.ndarray, black: np.ndarray, uniform: np.ndarray | None,
                      levels: tuple[float, ...], saturation_dn: float) -> tuple[np.ndarray, np.ndarray]:
    """Each camera pixel's signal above black under full projector light.

    Parameters
    ----------
    white, black : (H, W) integer or float
        Frames under full and zero projector input.
    uniform : (K, H, W) or None
        Frames under uniform linear-light levels `levels` (each in (0, 1)).
    levels : tuple of K floats
    saturation_dn : float
        Camera level at and above which a pixel counts as saturated.

    Returns
    -------
    signal : (H, W) float32
        ``(frame - black) / level`` from the brightest unsaturated frame; where even the
        dimmest saturates, the lower bound ``(saturation_dn - black) / min(levels)``.
    unbounded : (H, W) bool
        True where the signal is only that lower bound.
    """
    white = np.asarray(white, np.float32)
    black = np.asarray(black, np.float32)
    if white.shape != black.shape or white.ndim != 2:
        raise HDRError(f"white {white.shape} and black {black.shape} must be equal (H, W) frames")
    frames = [white]
    lv = [1.0]
    if uniform is not None and len(levels):
        uniform = np.asarray(uniform, np.float32)
        if uniform.shape != (len(levels),) + white.shape:
            raise HDRError(f"uniform frames {uniform.shape} do not match {len(levels)} levels of "
                           f"{white.shape} frames")
        if not all(0.0 < float(x) < 1.0 for x in levels):
            raise HDRError(f"uniform levels {levels} must lie in (0, 1)")
        order = np.argsort(levels)[::-1]
        frames += [uniform[i] for i in order]
        lv += [float(levels[i]) for i in order]
    signal = np.full(white.shape, np.nan, np.float32)
    for frame, level in zip(frames, lv):
        take = np.isnan(signal) & (frame < saturation_dn)
        signal[take] = (frame[take] - black[take]) / np.float32(level)
    unbounded = np.isnan(signal)
    signal[unbounded] = (np.float32(saturation_dn) - black[unbounded]) / np.float32(min(lv))
    return np.maximum(signal, 0.0), unbounded


def splat_max(corr: Correspondence, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-pixel values moved into projector space, the largest kept per projector pixel.

    Each decoded camera pixel lands on the four projector pixels around its (u, v) (its
    footprint is about a projector pixel wide), so a camera denser than the projector leaves
    few holes.

    Parameters
    ----------
    corr : Correspondence
    values : (H, W) float
        Per camera pixel, e.g. the full-light signal.

    Returns
    -------
    splat : (H_p, W_p) float32
        Maximum of the values landing on each projector pixel; 0 where none did.
    hit : (H_p, W_p) bool
        Where at least one camera pixel landed.
    """
    values = np.asarray(values, np.float32)
    if values.shape != corr.shape:
        raise HDRError(f"values of shape {values.shape} do not match the {corr.shape} correspondence")
    pw, ph = corr.proj_size
    ys, xs = np.nonzero(corr.mask & np.isfinite(values))
    u, v, val = corr.u[ys, xs], corr.v[ys, xs], values[ys, xs]
    x0, y0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    cols = np.concatenate([x0, x0 + 1, x0, x0 + 1])
    rows = np.concatenate([y0, y0, y0 + 1, y0 + 1])
    vals = np.tile(val, 4)
    inside = (cols >= 0) & (cols < pw) & (rows >= 0) & (rows < ph)
    flat = rows[inside] * pw + cols[inside]
    out = np.zeros(pw * ph, np.float32)
    np.maximum.at(out, flat, vals[inside])
    hit = np.zeros(pw * ph, bool)
    hit[flat] = True
    return out.reshape(ph, pw), hit.reshape(ph, pw)


def weights_from_signal(signal_proj: np.ndarray, hit: np.ndarray, target: float, *,
                        w_min: float = 1 / 32, fill_px: int = 4, spread_px: int = 2,
                        blur_sigma_px: float = 1.0) -> np.ndarray:
    """Projector weight map from full-light signals in projector space.

    Parameters
    ----------
    signal_proj : (H_p, W_p) float
        Brightest full-light signal above black landing on each projector pixel (`splat_max`).
    hit : (H_p, W_p) bool
        Projector pixels that some camera pixel saw.
    target : float
        Signal above black (camera digital numbers) to bring each surface to.
    w_min : float
        Smallest weight, in (0, 1].
    fill_px : int
        Holes (projector pixels no camera pixel landed on) up to this far from a hit are filled
        by dilation of the signal; farther ones, which no camera pixel sees, get weight 1.
    spread_px : int
        Radius of the erosion of the weights (brightest neighbour wins) that absorbs
        correspondence errors.
    blur_sigma_px : float
        Gaussian blur of the weights after the erosion, projector pixels.

    Returns
    -------
    (H_p, W_p) float32 in [w_min, 1]
    """
    if not 0.0 < w_min <= 1.0:
        raise HDRError(f"w_min = {w_min} must lie in (0, 1]")
    if not target > 0:
        raise HDRError(f"target signal {target} must be > 0")
    sig = np.where(hit, np.asarray(signal_proj, np.float32), np.float32(0))
    known = hit.copy()
    cross = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
    for _ in range(max(0, fill_px)):
        grown = cv2.dilate(sig, cross)
        reached = cv2.dilate(known.astype(np.uint8), cross).astype(bool) & ~known
        if not reached.any():
            break
        sig[reached] = grown[reached]
        known |= reached
    with np.errstate(divide="ignore"):
        w = np.where(sig > 0, np.float32(target) / sig, np.float32(1.0)).astype(np.float32)
    w = np.clip(w, w_min, 1.0)
    if spread_px > 0:
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * spread_px + 1, 2 * spread_px + 1))
        w = cv2.erode(w, disk, borderType=cv2.BORDER_REPLICATE)
    if blur_sigma_px > 0:
        w = cv2.GaussianBlur(w, (0, 0), blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
    return np.clip(w, w_min, 1.0).astype(np.float32)


def weight_at_camera(corr: Correspondence, weights: np.ndarray) -> np.ndarray:
    """The weight each decoded camera pixel receives, (H, W) float32 (bilinear); NaN where
    not decoded."""
    u = np.where(corr.mask, corr.u, np.float32(-1e4)).astype(np.float32)
    v = np.where(corr.mask, corr.v, np.float32(-1e4)).astype(np.float32)
    out = cv2.remap(np.asarray(weights, np.float32), u, v, cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
    out[~corr.mask] = np.nan
    return out


def reduce_saturated(weights: np.ndarray, corr: Correspondence, frame: np.ndarray,
                     black: np.ndarray, saturation_dn: float, target_dn: float, *,
                     w_min: float, spread_px: int = 2) -> tuple[np.ndarray, float]:
    """One refinement step: cut the weight where the weighted white still saturates.

    A saturated camera pixel's signal is at least ``(saturation_dn - black) / w``; its
    projector pixels get at most ``target / that`` and at most half their weight, spread by
    `spread_px` like the map itself.

    Returns
    -------
    weights : (H_p, W_p) float32
    saturated_fraction : float
        Fraction of decoded camera pixels that were saturated in `frame`.
    """
    frame = np.asarray(frame, np.float32)
    w_cam = weight_at_camera(corr, weights)
    sat = corr.mask & (frame >= saturation_dn) & np.isfinite(w_cam)
    fraction = float(sat.sum() / max(int(corr.mask.sum()), 1))
    if not sat.any():
        return weights, fraction
    bound = (np.float32(saturation_dn) - np.asarray(black, np.float32)) / np.maximum(w_cam, 1e-6)
    want = np.where(sat, np.minimum(np.float32(target_dn) / np.maximum(bound, 1e-6), 0.5 * w_cam),
                    np.nan).astype(np.float32)
    # Splat 1/want (a "signal") so the smallest wanted weight wins per projector pixel.
    sub = Correspondence(corr.u, corr.v, sat, corr.quality, corr.proj_size)
    inv, hit = splat_max(sub, np.where(sat, 1.0 / want, np.nan))
    if spread_px > 0:
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * spread_px + 1, 2 * spread_px + 1))
        inv = cv2.dilate(inv, disk)
        hit = cv2.dilate(hit.astype(np.uint8), disk).astype(bool)
    cut = np.where(hit, 1.0 / np.maximum(inv, 1e-6), 1.0).astype(np.float32)
    return np.clip(np.minimum(weights, cut), w_min, 1.0).astype(np.float32), fraction


def apply_weights(frames: np.ndarray, weights: np.ndarray,
                  response: ProjectorResponse | None = None) -> np.ndarray:
    """Patterns multiplied by a weight map in linear light, as projector input levels.

    Parameters
    ----------
    frames : (M, H_p, W_p) or (H_p, W_p) uint8
        Patterns as desired linear light (255 = full).
    weights : (H_p, W_p) float in [0, 1]
    response : ProjectorResponse, optional
        The projector's measured response; the weighted light is mapped through its inverse.
        None for a projector taken as linear.

    Returns
    -------
    uint8 array of `frames`' shape
    """
    frames = np.asarray(frames)
    weights = np.asarray(weights, np.float32)
    if frames.dtype != np.uint8:
        raise HDRError(f"patterns must be uint8, got {frames.dtype}")
    if frames.shape[-2:] != weights.shape:
        raise HDRError(f"weight map {weights.shape} does not match patterns of {frames.shape[-2:]}")
    if not (np.all(np.isfinite(weights)) and weights.min() >= 0.0 and weights.max() <= 1.0):
        raise HDRError("weights must lie in [0, 1]")
    light = frames.astype(np.float32) * (weights / np.float32(255.0))
    if response is not None:
        light = response.inverse(light).astype(np.float32)
    return np.clip(np.rint(light * np.float32(255.0)), 0, 255).astype(np.uint8)


def linear_levels(levels: np.ndarray, response: ProjectorResponse | None) -> np.ndarray:
    """Projector input (uint8) that emits the linear-light `levels` in [0, 1]."""
    light = np.asarray(levels, np.float64)
    if response is not None:
        light = response.inverse(light)
    return np.clip(np.rint(light * 255.0), 0, 255).astype(np.uint8)


def fuse_exposures(stacks: list[np.ndarray], exposures_ms: list[float], saturation_dn: float,
                   mode: str = "longest") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fuse one pattern stack captured at several exposures into one, per camera pixel.

    The same exposure choice (or weighting) is used for every frame of a pixel, so the
    comparisons the decoder makes between frames stay between like measurements.

    Parameters
    ----------
    stacks : list of (M, H, W) integer arrays
        The stack at each exposure.
    exposures_ms : list of float
        Exposure of each stack, ms, > 0.
    saturation_dn : float
        A pixel is saturated at an exposure when any of its frames reaches this.
    mode : {"longest", "weighted"}
        ``"longest"``: the longest unsaturated exposure, scaled; ``"weighted"``: sum of the
        unsaturated exposures' values over the sum of their exposure times (the
        maximum-likelihood radiance for shot noise).

    Returns
    -------
    fused : (M, H, W) float32
        In digital numbers of the longest exposure (may exceed its full scale).
    valid : (H, W) bool
        Some exposure is unsaturated there.
    chosen : (H, W) int16
        Index (into `exposures_ms`) of the longest unsaturated exposure, -1 where none.
    """
    if mode not in ("longest", "weighted"):
        raise HDRError(f"fusion mode {mode!r}: expected 'longest' or 'weighted'")
    if len(stacks) != len(exposures_ms) or not stacks:
        raise HDRError(f"{len(stacks)} stacks for {len(exposures_ms)} exposures")
    t = np.asarray(exposures_ms, np.float64)
    if not np.all(t > 0):
        raise HDRError(f"exposures {list(exposures_ms)} must be > 0")
    shape = np.shape(stacks[0])
    for i, s in enumerate(stacks):
        if np.shape(s) != shape or len(shape) != 3:
            raise HDRError(f"stack {i} has shape {np.shape(s)}, stack 0 has {shape}; all must be (M, H, W)")
    t_ref = float(t.max())
    unsat = [np.max(s, axis=0) < saturation_dn for s in stacks]
    order = np.argsort(-t)                      # longest first
    chosen = np.full(shape[1:], -1, np.int16)
    for i in order[::-1]:                       # shortest first, so the longest wins
        chosen[unsat[i]] = i
    valid = chosen >= 0
    fused = np.zeros(shape, np.float32)
    if mode == "longest":
        for i in range(len(stacks)):
            pick = chosen == i
            if pick.any():
                fused[:, pick] = stacks[i][:, pick].astype(np.float32) * np.float32(t_ref / t[i])
        # Nothing unsaturated: the shortest exposure, saturated as it is.
        short = int(np.argmin(t))
        none = ~valid
        fused[:, none] = stacks[short][:, none].astype(np.float32) * np.float32(t_ref / t[short])
    else:
        total_t = np.zeros(shape[1:], np.float32)
        for i in range(len(stacks)):
            m = unsat[i]
            fused[:, m] += stacks[i][:, m].astype(np.float32)
            total_t[m] += np.float32(t[i])
        short = int(np.argmin(t))
        none = ~valid
        fused[:, none] = stacks[short][:, none].astype(np.float32)
        total_t[none] = np.float32(t[short])
        fused *= np.float32(t_ref) / total_t
    return fused, valid, chosen
