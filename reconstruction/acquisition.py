"""Acquisition of one viewpoint: drive a `rig.rig.Rig` through a pattern stack, check every
frame, store the stack, and turn stored stacks into correspondences and clouds.

`acquire_view` shows each pattern with ``rig.project_and_capture`` and checks, as the frames
arrive, that each one shows the pattern it should. A camera that returns a frame exposed
before the projector switched (projector-camera latency) gives a copy of the previous
pattern's image; the checks catch it from relations that hold whatever the scene is:

- white and black: white must exceed black on lit surface;
- each Gray bit and its inverse (also the complementary bit): on the pixels the decoder takes
  as lit, where both frames are clearly above or below the white/black midpoint, one must be
  above and the other below (a late inverse repeats the pattern, a late pattern repeats the
  previous frame);
- each phase-shifted frame must differ from the frame captured before it on most well-lit
  pixels (consecutive phase steps differ nearly everywhere; a late frame is a copy).

The frames of the weight-map measurement are checked by their level relative to white: a
uniform frame must be uniform and dimmer than the one before; a weighted white must be at
full white where the weight is 1 (a late copy of the dim uniform frame before it would hide
saturation; a late copy of the previous weighted white is not caught and only makes the map
one refinement step darker). A frame that fails is recaptured: the pattern is shown and captured twice and
the second frame kept, so a camera that is always one frame late still ends with the right
images. After `max_recaptures` failed attempts `AcquisitionError` names the frame.

The stack is written (`reconstruction.stack.save_stack`) as soon as it is complete, with its
metadata (exposure, gain, bit depth, saturation level, encoder positions, per-frame
timestamps, recaptures, HDR details), then decoded; `decode_view` and `reconstruct_view`
work from a stored stack alone, without the rig.

HDR (`reconstruction.hdr`): ``hdr="weights"`` captures the ordinary stack (kept in
``hdr_probe/``), a few uniform frames and weighted-white checks, then the stack with every
pattern multiplied by the weight map (``hdr_weights.npz``); ``hdr="exposures"`` captures the
whole stack at several exposures (kept in ``exposure_NN/``) and stores their per-pixel fusion.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from datetime import datetime, timezone
from functools import partial
from pathlib import Path
from typing import Any, Callable

import numpy as np

from reconstruction.decode import (Correspondence, decode, decode_capture,
                                   decode_opencv_graycode)
from reconstruction.errors import DecodeError, ReconstructionError
from reconstruction.hdr import (WeightMap, apply_weights, full_light_signal, fuse_exposures,
                                linear_levels, reduce_saturated, splat_max, weight_at_camera,
                                weights_from_signal)
from reconstruction.patterns import FrameLayout, OpenCVGrayCodeSet, PatternSet, generate
from reconstruction.response import ProjectorResponse, correct_pattern
from reconstruction.stack import CaptureStack, save_stack
from reconstruction.triangulate import TriangulatedCloud, to_world, triangulate
from rig.head import HeadGeometry, PinholeModel

#: ``progress(frames_done, frames_planned, frame_name)`` after every captured frame.
Progress = Callable[[int, int, str], None]

HDR_MODES = (None, "weights", "exposures")
#: How far (degrees) an axis may drift during one stack before the capture is refused.
POSITION_TOLERANCE_DEG = 0.05
# Pixels whose white - black reaches this fraction of full scale carry the latency checks:
# there a copy of the previous frame differs from the right one by far more than the noise.
_WELL_LIT = 0.2
# White - black (8-bit grey levels) from which the decoder takes a pixel as lit.
_SHADOW = 20.0


class AcquisitionError(ReconstructionError, RuntimeError):
    """A viewpoint could not be captured consistently (a frame that never shows its pattern,
    an axis that moved during the stack, nothing lit)."""


@dataclass(frozen=True)
class WeightOptions:
    """How the HDR weight map is measured (see `reconstruction.hdr`).

    Attributes
    ----------
    target_fraction : float
        Level, as a fraction of the camera's full scale, the brightest surface is brought to.
    w_min : float
        Smallest projector weight.
    probe_levels : tuple of float
        Uniform linear-light levels in (0, 1) captured besides full white, to measure pixels
        that full light saturates; their smallest sets how bright a surface can be handled.
    max_iterations : int
        Weighted-white frames used to find and cut what still saturates.
    fill_px, spread_px, blur_sigma_px
        As `reconstruction.hdr.weights_from_signal`.
    """

    target_fraction: float = 0.8
    w_min: float = 1 / 32
    probe_levels: tuple[float, ...] = (0.25, 0.0625)
    max_iterations: int = 3
    fill_px: int = 4
    spread_px: int = 2
    blur_sigma_px: float = 1.0


@dataclass(frozen=True)
class FrameChecks:
    """Thresholds of the latency checks (see the module docstring).

    Attributes
    ----------
    enabled : bool
    max_recaptures : int
        Attempts to recapture a frame that fails before giving up.
    min_pixels : int
        Fewest well-lit (or clear) pixels a check needs to say anything; below that it passes.
    pair_agreement : float
        Fraction of clear pixels on which a Gray pattern and its inverse must disagree.
    changed_fraction : float
        Fraction of well-lit pixels on which a phase frame must differ from the previous
        frame by more than a tenth of white - black.
    """

    enabled: bool = True
    max_recaptures: int = 2
    min_pixels: int = 100
    pair_agreement: float = 0.9
    changed_fraction: float = 0.2


def _utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def _grey_scale(bit_depth: int) -> float:
    """Factor from 8-bit grey levels to this bit depth's."""
    return ((1 << bit_depth) - 1) / 255.0


class _Capturer:
    """Captures checked stacks from one rig for one `acquire_view` call."""

    def __init__(self, rig: Any, checks: FrameChecks, progress: Progress | None, planned: int,
                 saturation_fraction: float) -> None:
        self.rig = rig
        self.checks = checks
        self.progress = progress
        self.planned = planned
        self.done = 0
        self.captured = 0
        self.saturation_fraction = saturation_fraction

    @property
    def bit_depth(self) -> int:
        return int(self.rig.camera.bit_depth)

    @property
    def max_dn(self) -> int:
        return (1 << self.bit_depth) - 1

    @property
    def saturation_dn(self) -> float:
        return self.saturation_fraction * self.max_dn

    def blank(self) -> None:
        """Dark projector before a stack, so a late first frame shows black, not an unknown
        image."""
        with self.rig.guard("projector", "blanking before a stack"):
            self.rig.projector.blank()

    def shoot(self, image: np.ndarray) -> tuple[np.ndarray, float]:
        frame = self.rig.project_and_capture(image)
        self.captured += 1
        return np.asarray(frame), time.time()

    def tick(self, name: str) -> None:
        self.done += 1
        if self.progress is not None:
            self.progress(self.done, max(self.planned, self.done), name)

    def positions(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.rig.positions().items()}

    def settings(self) -> dict[str, Any]:
        cam = self.rig.camera
        return {"exposure_ms": float(cam.exposure_ms), "gain": float(cam.gain),
                "bit_depth": self.bit_depth, "saturation_dn": self.saturation_dn,
                "camera_resolution": list(cam.resolution),
                "projector_resolution": list(self.rig.projector.resolution)}

    def level_checked(self, image: np.ndarray, name: str, white: np.ndarray, black: np.ndarray,
                      check: Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[str | None, float]]
                      ) -> tuple[np.ndarray, float]:
        """One frame checked by `check(relative_level, well_lit_mask, frame)`, where the
        relative level is ``(frame - black) / (white - black)``; returns the frame and what
        `check` measured."""
        signal = white - black
        well = (signal >= _WELL_LIT * self.max_dn) & (white < self.saturation_dn)
        attempts = 0
        while True:
            frame, _ = self.shoot(image)
            if attempts:
                frame, _ = self.shoot(image)
            if not self.checks.enabled or int(well.sum()) < self.checks.min_pixels:
                reason, value = None, float("nan")
            else:
                rel = (frame.astype(np.float32) - black) / np.maximum(signal, 1.0)
                reason, value = check(rel, well, frame)
            if reason is None:
                break
            attempts += 1
            if attempts > self.checks.max_recaptures:
                raise AcquisitionError(f"frame {name!r} does not show its pattern after "
                                       f"{self.checks.max_recaptures} recaptures: {reason}; "
                                       "check the projector-camera latency")
        self.tick(name)
        return frame, value

    # -- the checked stack ---------------------------------------------------------------

    def stack(self, images: np.ndarray, layout: FrameLayout, label: str, require_lit: bool = True
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Capture `images` (M, H_p, W_p) uint8 in layout order, checking each frame.

        Returns the (M, H, W) frames and metadata (settings, positions, timestamps,
        recaptures)."""
        n = layout.n_frames
        if len(images) != n:
            raise AcquisitionError(f"{label}: {len(images)} images for a layout of {n} frames")
        roles: dict[int, tuple] = {layout.black: ("white-black",)}
        for ax in (layout.col, layout.row):
            pairs = list(ax.gray) + ([ax.extra] if ax.extra is not None else [])
            for p, q in pairs:
                roles[q] = ("pair", p)
        order = [layout.white, layout.black] + [i for i in range(n) if i not in (layout.white, layout.black)]
        for k, i in enumerate(order):
            if i in {j for ax in (layout.col, layout.row) for j in ax.phase}:
                roles[i] = ("changed", order[k - 1])

        meta: dict[str, Any] = self.settings()
        before = self.positions()
        meta["started_utc"] = _utc_now()
        captured_before = self.captured
        frames: list[np.ndarray | None] = [None] * n
        stamps = [0.0] * n
        recaptures: dict[str, int] = {}
        checked = self.checks.enabled
        self.blank()
        for i in order:
            frames[i], stamps[i] = self.shoot(images[i])
            attempts = 0
            while self.checks.enabled:
                reason, redo = self._check(i, roles.get(i), frames, layout, require_lit)
                if reason is None:
                    break
                if reason == "skip":
                    checked = False
                    break
                attempts += 1
                name = layout.names[i]
                if attempts > self.checks.max_recaptures:
                    raise AcquisitionError(
                        f"{label}: frame {i} ({name!r}) does not show its pattern after "
                        f"{self.checks.max_recaptures} recaptures: {reason}; check the "
                        "projector-camera latency (frames exposed before the projector switched)")
                recaptures[name] = recaptures.get(name, 0) + 1
                for j in redo:
                    # Twice: a camera one frame late returns the right image the second time.
                    self.shoot(images[j])
                    frames[j], stamps[j] = self.shoot(images[j])
            self.tick(layout.names[i])
        after = self.positions()
        for axis, pos in before.items():
            if abs(after.get(axis, pos) - pos) > POSITION_TOLERANCE_DEG:
                raise AcquisitionError(f"{label}: the {axis} moved from {pos:.3f}° to "
                                       f"{after[axis]:.3f}° during the capture")
        meta.update({"finished_utc": _utc_now(), "positions_deg": before,
                     "timestamps_s": stamps, "frames_captured": self.captured - captured_before,
                     "recaptures": recaptures, "latency_checked": checked})
        return np.stack(frames), meta

    def _check(self, i: int, role: tuple | None, frames: list, layout: FrameLayout,
               require_lit: bool) -> tuple[str | None, list[int]]:
        """(None, []) if frame i passes; ("skip", []) when nothing is lit enough to check the
        stack (only where `require_lit` is False); else (reason, frames to recapture)."""
        if role is None:
            return None, []
        c = self.checks
        if role[0] == "white-black":
            white, black = (frames[layout.white].astype(np.float32),
                            frames[layout.black].astype(np.float32))
            lit = int(((white - black) >= _SHADOW * _grey_scale(self.bit_depth)).sum())
            if lit >= c.min_pixels:
                return None, []
            if not require_lit:
                return "skip", []
            return (f"white exceeds black on only {lit} pixels (fewer than {c.min_pixels}): "
                    "nothing lit, or a late frame", [layout.white, layout.black])
        white = frames[layout.white].astype(np.float32)
        black = frames[layout.black].astype(np.float32)
        if role[0] == "pair":
            p = role[1]
            fp, fq = frames[p].astype(np.float32), frames[i].astype(np.float32)
            mid = 0.5 * (white + black)
            quarter = 0.25 * (white - black)
            # Binary patterns: saturation does not matter, and every pixel the decoder would
            # take counts (a late frame may differ from the right one only on dim surfaces).
            lit = (white - black) >= _SHADOW * _grey_scale(self.bit_depth)
            clear = lit & (np.abs(fp - mid) > quarter) & (np.abs(fq - mid) > quarter)
            n_clear = int(clear.sum())
            if n_clear < c.min_pixels:
                return None, []
            agree = float(((fp > mid) != (fq > mid))[clear].mean())
            if agree >= c.pair_agreement:
                return None, []
            return (f"pattern and inverse disagree on only {agree:.0%} of {n_clear} clear pixels "
                    f"(need {c.pair_agreement:.0%})", [p, i])
        reason = self._changed(frames[i], frames[role[1]], white, black)
        return (None, []) if reason is None else (reason, [i])

    def _changed(self, frame: np.ndarray, previous: np.ndarray, white: np.ndarray,
                 black: np.ndarray) -> str | None:
        """None if `frame` differs from `previous` on enough well-lit pixels."""
        c = self.checks
        signal = white - black
        f, g = frame.astype(np.float32), previous.astype(np.float32)
        well = (signal >= _WELL_LIT * self.max_dn) & (f < self.saturation_dn) & (g < self.saturation_dn)
        n = int(well.sum())
        if n < c.min_pixels:
            return None
        changed = float((np.abs(f - g) > 0.1 * signal)[well].mean())
        if changed >= c.changed_fraction:
            return None
        return (f"differs from the previous frame on only {changed:.0%} of {n} well-lit pixels "
                f"(need {c.changed_fraction:.0%}): a copy of the previous pattern's image")


def _uniform_level(rel: np.ndarray, well: np.ndarray, frame: np.ndarray, *, previous: float
                   ) -> tuple[str | None, float]:
    """A uniform frame is uniform relative to white, and dimmer than the uniform frame before
    (`previous`, NaN for none), whatever the projector's response."""
    q25, ratio, q75 = (float(x) for x in np.percentile(rel[well], [25, 50, 75]))
    if q75 - q25 > 0.2:
        return (f"not uniform: its level relative to white spans {q25:.2f}..{q75:.2f} "
                "(interquartile) over the well-lit pixels, a pattern frame's image"), ratio
    if np.isfinite(previous) and ratio >= 0.8 * previous:
        return (f"relative level {ratio:.3f} is not below the previous, brighter uniform "
                f"frame's {previous:.3f}: a copy of it"), ratio
    return None, ratio


def _full_where_unweighted(rel: np.ndarray, well: np.ndarray, frame: np.ndarray, *,
                           full: np.ndarray, min_pixels: int) -> tuple[str | None, float]:
    """A weighted white is at white's level where the weight is (nearly) 1."""
    sel = well & full
    if int(sel.sum()) < min_pixels:
        return None, float("nan")
    level = float(np.median(rel[sel]))
    if level < 0.8:
        return (f"only {level:.0%} of white where the weight is 1: a copy of the dimmer frame "
                "before it"), level
    return None, level


def _projected(frames: np.ndarray, response: ProjectorResponse | None) -> np.ndarray:
    """Patterns as projector input: linear light through the response's inverse if known."""
    if response is None:
        return frames
    return np.stack([correct_pattern(f, response) for f in frames])


def _check_out_dir(out_dir: str | Path | None) -> Path | None:
    if out_dir is None:
        return None
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise AcquisitionError(f"{out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    return out


def acquire_view(rig: Any, patterns: PatternSet | OpenCVGrayCodeSet, out_dir: str | Path | None = None,
                 *, hdr: str | None = None, response: ProjectorResponse | None = None,
                 exposures_ms: list[float] | None = None, fusion: str = "longest",
                 weight_options: WeightOptions = WeightOptions(),
                 checks: FrameChecks = FrameChecks(), saturation_fraction: float = 0.97,
                 progress: Progress | None = None) -> CaptureStack:
    """Capture one viewpoint's pattern stack from a connected rig, store it and decode it.

    Parameters
    ----------
    rig : rig.rig.Rig
        Connected; its axes already at the viewpoint (they must not move during the stack).
    patterns : PatternSet or OpenCVGrayCodeSet
        At the projector's resolution.
    out_dir : path, optional
        Where the stack goes (``stack.json`` + one PNG per frame, see `reconstruction.stack`),
        with ``correspondence.npz`` (the decoded view), and for HDR ``hdr_probe/`` and
        ``hdr_weights.npz`` or ``exposure_NN/``. Nothing is written when None.
    hdr : {None, "weights", "exposures"}
        None: the ordinary stack. "weights": projector weight maps. "exposures": the stack at
        each of `exposures_ms`, fused per pixel by `fusion`.
    response : ProjectorResponse, optional
        Measured projector response; patterns (and weights) are then applied in linear light.
    exposures_ms : list of float, optional
        For "exposures"; default the camera's exposure and 1/4 and 1/16 of it.
    fusion : {"longest", "weighted"}
        See `reconstruction.hdr.fuse_exposures`.
    weight_options : WeightOptions
    checks : FrameChecks
        Latency checks and recapture bound.
    saturation_fraction : float
        Fraction of the camera's full scale from which a pixel counts as saturated.
    progress : callable, optional
        ``progress(done, planned, name)`` after each frame.

    Returns
    -------
    CaptureStack
        The stack to decode (for "weights", the weighted one; for "exposures", the fused one
        in uint16 digital numbers of the longest exposure times ``meta["dn_scale"]``), with its
        metadata; ``meta["hdr"]`` says how it was made and how many frames it took.

    Raises
    ------
    AcquisitionError
        A frame that does not show its pattern after the recaptures, an axis that moved, a bad
        option.
    rig.errors.DeviceError
        A device fault (the rig is made safe first).
    """
    if hdr not in HDR_MODES:
        raise AcquisitionError(f"hdr={hdr!r}: expected one of {list(HDR_MODES)}")
    if not 0.5 <= saturation_fraction <= 1.0:
        raise AcquisitionError(f"saturation_fraction={saturation_fraction} must lie in [0.5, 1]")
    proj_size = tuple(rig.projector.resolution)
    if (patterns.width, patterns.height) != proj_size:
        raise AcquisitionError(f"patterns are for a {patterns.width}x{patterns.height} projector, "
                               f"the rig's is {proj_size[0]}x{proj_size[1]}")
    if hdr == "weights" and not isinstance(patterns, PatternSet):
        raise AcquisitionError("hdr='weights' needs a scanrig PatternSet (Gray code + phase)")
    out = _check_out_dir(out_dir)
    layout = patterns.layout()
    base, _ = generate(patterns)
    n = layout.n_frames

    if hdr is None:
        cap = _Capturer(rig, checks, progress, n, saturation_fraction)
        frames, meta = cap.stack(_projected(base, response), layout, "stack")
        meta.update({"hdr": None, "response_corrected": response is not None})
        stack = CaptureStack(frames, patterns, meta)
    elif hdr == "weights":
        stack = _acquire_weighted(rig, patterns, layout, base, out, response, weight_options,
                                  checks, saturation_fraction, progress)
    else:
        stack = _acquire_exposures(rig, patterns, layout, base, out, response, exposures_ms,
                                   fusion, checks, saturation_fraction, progress)
    if out is not None:
        save_stack(out, stack.frames, patterns, stack.meta)
        decode_view(stack).save(out / "correspondence.npz")
    return stack


def _acquire_weighted(rig, patterns: PatternSet, layout: FrameLayout, base: np.ndarray,
                      out: Path | None, response, opt: WeightOptions, checks: FrameChecks,
                      saturation_fraction: float, progress) -> CaptureStack:
    n = layout.n_frames
    planned = 2 * n + len(opt.probe_levels) + opt.max_iterations
    cap = _Capturer(rig, checks, progress, planned, saturation_fraction)
    probe_frames, probe_meta = cap.stack(_projected(base, response), layout, "HDR probe stack")
    probe_meta.update({"hdr": {"mode": "probe"}, "response_corrected": response is not None})
    probe = CaptureStack(probe_frames, patterns, probe_meta)
    if out is not None:
        save_stack(out / "hdr_probe", probe_frames, patterns, probe_meta)
    # Gray codes against their inverses decode where full light saturates; the clipped
    # sinusoids still place those pixels within a pixel or so, enough for a weight map.
    corr = decode_capture(probe)
    if not corr.mask.any():
        raise AcquisitionError("HDR probe stack decoded no pixel: nothing to build a weight map on")
    white = probe_frames[layout.white].astype(np.float32)
    black = probe_frames[layout.black].astype(np.float32)
    h, w = base.shape[1:]
    uniform = []
    previous = float("nan")
    for level in sorted(opt.probe_levels, reverse=True):
        image = np.full((h, w), linear_levels(np.array([level]), response)[0], np.uint8)
        frame, previous = cap.level_checked(image, f"uniform_{level:g}", white, black,
                                            partial(_uniform_level, previous=previous))
        uniform.append(frame)
    signal, _ = full_light_signal(white, black, np.stack(uniform) if uniform else None,
                                  tuple(sorted(opt.probe_levels, reverse=True)), cap.saturation_dn)
    black_level = float(np.median(black[corr.mask]))
    target = opt.target_fraction * cap.max_dn - black_level
    if target <= 0:
        raise AcquisitionError(f"HDR target {opt.target_fraction:.0%} of full scale is below the "
                               f"camera's black level ({black_level:.1f} DN)")
    sig_proj, hit = splat_max(corr, signal)
    weights = weights_from_signal(sig_proj, hit, target, w_min=opt.w_min, fill_px=opt.fill_px,
                                  spread_px=opt.spread_px, blur_sigma_px=opt.blur_sigma_px)
    fractions: list[float] = []
    white_pattern = base[layout.white]
    for k in range(opt.max_iterations):
        full = weight_at_camera(corr, weights) >= 0.95
        frame, _ = cap.level_checked(apply_weights(white_pattern, weights, response),
                                     f"weighted_white_{k}", white, black,
                                     partial(_full_where_unweighted, full=full,
                                             min_pixels=checks.min_pixels))
        weights, frac = reduce_saturated(weights, corr, frame, black, cap.saturation_dn, target,
                                         w_min=opt.w_min, spread_px=opt.spread_px)
        fractions.append(frac)
        if frac == 0.0:
            break
    wmap = WeightMap(weights, target + black_level, opt.w_min, len(fractions),
                     len(opt.probe_levels) + len(fractions), fractions)
    cap.planned = cap.done + n          # the refinement may have ended early
    frames, meta = cap.stack(apply_weights(base, weights, response), layout, "HDR weighted stack")
    meta.update({"response_corrected": response is not None, "hdr": {
        "mode": "weights", "weights_file": "hdr_weights.npz", "probe_dir": "hdr_probe",
        "target_dn": wmap.target_dn, "w_min": opt.w_min, "probe_levels": list(opt.probe_levels),
        "iterations": wmap.iterations, "saturated_fraction": fractions,
        "weight_min": float(weights.min()), "weight_mean": float(weights.mean()),
        "frames_total": cap.captured, "frames_nominal": 2 * n + wmap.extra_frames}})
    if out is not None:
        wmap.save(out / "hdr_weights.npz")
    return CaptureStack(frames, patterns, meta)


def _acquire_exposures(rig, patterns, layout: FrameLayout, base: np.ndarray, out: Path | None,
                       response, exposures_ms, fusion: str, checks: FrameChecks,
                       saturation_fraction: float, progress) -> CaptureStack:
    if fusion not in ("longest", "weighted"):
        raise AcquisitionError(f"fusion={fusion!r}: expected 'longest' or 'weighted'")
    camera = rig.camera
    t0 = float(camera.exposure_ms)
    exps = [float(t) for t in (exposures_ms if exposures_ms is not None else (t0, t0 / 4, t0 / 16))]
    if not exps or not all(np.isfinite(t) and t > 0 for t in exps):
        raise AcquisitionError(f"exposures_ms={exposures_ms!r} must be positive numbers")
    n = layout.n_frames
    cap = _Capturer(rig, checks, progress, n * len(exps), saturation_fraction)
    images = _projected(base, response)
    stacks, metas = [], []
    longest = int(np.argmax(exps))
    try:
        for k, t in enumerate(exps):
            with rig.guard("camera", f"setting the exposure to {t:g} ms"):
                camera.exposure_ms = t
            frames, meta = cap.stack(images, layout, f"stack at {t:g} ms", require_lit=k == longest)
            meta.update({"hdr": {"mode": "exposure", "index": k}, "response_corrected": response is not None})
            if out is not None:
                save_stack(out / f"exposure_{k:02d}", frames, patterns, meta)
            stacks.append(frames)
            metas.append(meta)
    finally:
        with rig.guard("camera", f"restoring the exposure to {t0:g} ms"):
            camera.exposure_ms = t0
    sat = cap.saturation_dn
    fused, valid, chosen = fuse_exposures(stacks, exps, sat, fusion)
    ratio = max(exps) / min(exps)
    # Fused values reach full scale times the exposure ratio; keep them in uint16.
    dn_scale = min(1.0, 65535.0 / (cap.max_dn * ratio))
    stored = np.clip(np.rint(fused * np.float32(dn_scale)), 0, 65535).astype(np.uint16)
    meta = dict(metas[longest])
    meta.update({"exposure_ms": max(exps), "dn_scale": dn_scale,
                 "saturation_dn": sat * ratio * dn_scale,
                 "timestamps_s": [ts for m in metas for ts in m["timestamps_s"]],
                 "recaptures": {f"{k}:{name}": v for k, m in enumerate(metas)
                                for name, v in m["recaptures"].items()},
                 "frames_captured": cap.captured, "hdr": {
                     "mode": "exposures", "exposures_ms": exps, "fusion": fusion,
                     "raw_dirs": [f"exposure_{k:02d}" for k in range(len(exps))],
                     "unsaturated_fraction": float(valid.mean()),
                     "chosen_counts": [int((chosen == k).sum()) for k in range(len(exps))],
                     "frames_total": cap.captured, "frames_nominal": n * len(exps)}})
    return CaptureStack(stored, patterns, meta)


def decode_view(stack: CaptureStack, *, min_contrast: float = 5.0, shadow_thresh: float = _SHADOW,
                min_modulation: float = 5.0, mask_saturated: bool = True) -> Correspondence:
    """Decode a captured (or loaded) stack, with thresholds in 8-bit grey levels.

    Thresholds are scaled to the stack's range (``meta["bit_depth"]`` and, for fused exposure
    stacks, ``meta["dn_scale"]``). Pixels where any frame reaches ``meta["saturation_dn"]``
    are rejected: a clipped sinusoid moves the phase by up to a pixel.

    Parameters
    ----------
    stack : CaptureStack
    min_contrast, shadow_thresh, min_modulation : float
        As `reconstruction.decode.decode`, in 8-bit grey levels.
    mask_saturated : bool

    Returns
    -------
    Correspondence
    """
    meta = stack.meta
    frames = stack.frames
    if "bit_depth" in meta:
        scale = _grey_scale(int(meta["bit_depth"])) * float(meta.get("dn_scale", 1.0))
    elif np.issubdtype(frames.dtype, np.integer):
        scale = _grey_scale(np.iinfo(frames.dtype).bits)
    else:
        raise DecodeError(f"stack frames of dtype {frames.dtype} need meta['bit_depth']")
    pat = stack.patterns
    if isinstance(pat, PatternSet):
        corr = decode(frames, pat, min_contrast=min_contrast * scale,
                      shadow_thresh=shadow_thresh * scale, min_modulation=min_modulation * scale)
    elif isinstance(pat, OpenCVGrayCodeSet):
        corr = decode_opencv_graycode(frames, pat.width, pat.height, white_thresh=min_contrast * scale,
                                      black_thresh=2.0 * shadow_thresh * scale)
    else:
        raise DecodeError(f"no decoder for patterns of type {type(pat).__name__}")
    if mask_saturated and meta.get("saturation_dn") is not None:
        saturated = frames.max(axis=0) >= float(meta["saturation_dn"])
        if saturated.any():
            corr.mask &= ~saturated
            corr.u[saturated] = np.nan
            corr.v[saturated] = np.nan
            corr.quality[saturated] = 0.0
    return corr


Models = tuple[PinholeModel, PinholeModel, np.ndarray]


def head_models(models: Any) -> Models:
    """(camera, projector, proj_from_cam) from a `Calibration` (anything with
    ``to_head_models()``), a `HeadGeometry`, or such a triple."""
    if hasattr(models, "to_head_models"):
        return models.to_head_models()
    if isinstance(models, HeadGeometry):
        return models.camera, models.projector, np.asarray(models.proj_from_cam, np.float64)
    if isinstance(models, tuple) and len(models) == 3 and isinstance(models[0], PinholeModel) \
            and isinstance(models[1], PinholeModel):
        return models[0], models[1], np.asarray(models[2], np.float64)
    raise AcquisitionError(f"need a Calibration, a HeadGeometry or (camera, projector, proj_from_cam), "
                           f"got {type(models).__name__}")


def reconstruct_view(stack: CaptureStack, models: Any, *, world_from_camera: np.ndarray | None = None,
                     max_reproj_px: float = 1.0, normals_knn: int | None = 24) -> TriangulatedCloud:
    """Decode a stack and triangulate it: the cloud of one viewpoint.

    What ``scanrig reconstruct STACK_DIR --calib calib.yml --out cloud.ply`` does::

        reconstruct_view(load_stack(STACK_DIR), Calibration.load("calib.yml")).save_ply("cloud.ply")

    Parameters
    ----------
    stack : CaptureStack
        As `acquire_view` returns or `reconstruction.stack.load_stack` reads.
    models : Calibration, HeadGeometry or (camera, projector, proj_from_cam)
    world_from_camera : (4, 4) float, optional
        Camera-to-world transform (mm), e.g. a marker-field pose or, for a known head,
        ``HeadGeometry.world_from_camera(**stack.meta["positions_deg"])``; the cloud is then
        returned in the world frame.
    max_reproj_px, normals_knn
        As `reconstruction.triangulate.triangulate`.

    Returns
    -------
    TriangulatedCloud
        Camera frame (or world frame), mm; colours are the white-minus-black signal
        normalised to its 99.9th percentile over decoded pixels (relative reflectance; under
        a weight map, of the weighted light).
    """
    camera, projector, proj_from_cam = head_models(models)
    corr = decode_view(stack)
    layout = stack.patterns.layout()
    signal = stack.frames[layout.white].astype(np.float32) - stack.frames[layout.black].astype(np.float32)
    top = float(np.percentile(signal[corr.mask], 99.9)) if corr.mask.any() else 1.0
    colour = np.clip(signal / max(top, 1e-6), 0.0, 1.0)
    cloud = triangulate(corr, camera, projector, proj_from_cam, white=colour,
                        max_reproj_px=max_reproj_px, normals_knn=normals_knn)
    return cloud if world_from_camera is None else to_world(cloud, world_from_camera)
