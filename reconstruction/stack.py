"""Capture stacks on disk: one PNG per frame plus a JSON file naming the patterns.

Directory layout::

    STACK_DIR/stack.json        {"format": "scanrig.stack/v1", "patterns": {...},
                                 "frames": ["000_white.png", ...], "meta": {...}}
    STACK_DIR/000_white.png     8- or 16-bit grey PNG, one per frame, in layout order

``patterns`` is a `PatternSet` (``"format": "scanrig.patterns/v1"``) or an
`OpenCVGrayCodeSet` (``"format": "scanrig.opencv-graycode/v1"``); ``meta`` is free-form JSON
(exposure, gain, encoder positions, ...).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pydantic import ValidationError

from reconstruction.errors import StackError
from reconstruction.patterns import OpenCVGrayCodeSet, PatternSet

STACK_FORMAT = "scanrig.stack/v1"
_PATTERN_TYPES: dict[str, type[PatternSet] | type[OpenCVGrayCodeSet]] = {
    "scanrig.patterns/v1": PatternSet,
    "scanrig.opencv-graycode/v1": OpenCVGrayCodeSet,
}


@dataclass
class CaptureStack:
    """The frames of one viewpoint and what was projected.

    Attributes
    ----------
    frames : (M, H, W) uint8 or uint16
        Camera frames in the order of ``patterns.layout()``.
    patterns : PatternSet or OpenCVGrayCodeSet
    meta : dict
        Free-form JSON-serialisable metadata (exposure, encoder positions, ...).
    """

    frames: np.ndarray
    patterns: PatternSet | OpenCVGrayCodeSet
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def layout_name(self) -> str:
        """``"scanrig"`` or ``"opencv-graycode"``."""
        return self.patterns.layout().kind


def save_stack(directory: str | Path, frames: np.ndarray,
               patterns: PatternSet | OpenCVGrayCodeSet, meta: dict[str, Any] | None = None) -> Path:
    """Write `frames` as PNGs and stack.json into `directory` (created if needed).

    Parameters
    ----------
    frames : (M, H, W) uint8 or uint16
        Must have as many frames as ``patterns.layout()``.
    patterns : PatternSet or OpenCVGrayCodeSet
    meta : dict, optional
        JSON-serialisable metadata.

    Returns
    -------
    Path of stack.json.
    """
    frames = np.asarray(frames)
    layout = patterns.layout()
    if frames.ndim != 3 or frames.shape[0] != layout.n_frames:
        raise StackError(f"frames of shape {frames.shape} do not fit the {layout.kind} layout "
                         f"({layout.n_frames} frames of (H, W))")
    if frames.dtype not in (np.uint8, np.uint16):
        raise StackError(f"frames must be uint8 or uint16 to be stored as PNG, got {frames.dtype}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    names = [f"{i:03d}_{name}.png" for i, name in enumerate(layout.names)]
    for name, frame in zip(names, frames):
        if not cv2.imwrite(str(directory / name), frame):
            raise StackError(f"{directory / name}: could not write frame")
    doc = {"format": STACK_FORMAT, "patterns": json.loads(patterns.to_json()),
           "frames": names, "meta": meta or {}}
    path = directory / "stack.json"
    try:
        path.write_text(json.dumps(doc, indent=2))
    except TypeError as e:
        raise StackError(f"{path}: metadata is not JSON-serialisable: {e}") from None
    return path


def load_stack(directory: str | Path) -> CaptureStack:
    """Read a stack written by `save_stack`; every frame must exist and share one shape/dtype."""
    directory = Path(directory)
    path = directory / "stack.json"
    try:
        doc = json.loads(path.read_text())
    except OSError as e:
        raise StackError(f"{path}: cannot read stack description: {e}") from None
    except json.JSONDecodeError as e:
        raise StackError(f"{path}: invalid JSON: {e}") from None
    if not isinstance(doc, dict) or doc.get("format") != STACK_FORMAT:
        raise StackError(f"{path}: not a {STACK_FORMAT} file (format={doc.get('format') if isinstance(doc, dict) else None!r})")
    spec = doc.get("patterns")
    kind = spec.get("format") if isinstance(spec, dict) else None
    if kind not in _PATTERN_TYPES:
        raise StackError(f"{path}: patterns.format {kind!r} is not one of {sorted(_PATTERN_TYPES)}")
    try:
        patterns = _PATTERN_TYPES[kind].model_validate(spec)
    except ValidationError as e:
        raise StackError(f"{path}: invalid patterns: {e}") from None
    names = doc.get("frames")
    layout = patterns.layout()
    if not isinstance(names, list) or len(names) != layout.n_frames:
        raise StackError(f"{path}: lists {len(names) if isinstance(names, list) else 'no'} frames, "
                         f"the {layout.kind} layout needs {layout.n_frames}")
    frames = []
    for name in names:
        image = cv2.imread(str(directory / name), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise StackError(f"{directory / name}: missing or unreadable frame")
        if image.ndim != 2:
            raise StackError(f"{directory / name}: expected a grey image, got shape {image.shape}")
        if frames and (image.shape != frames[0].shape or image.dtype != frames[0].dtype):
            raise StackError(f"{directory / name}: {image.shape} {image.dtype} differs from the first "
                             f"frame's {frames[0].shape} {frames[0].dtype}")
        frames.append(image)
    meta = doc.get("meta", {})
    if not isinstance(meta, dict):
        raise StackError(f"{path}: meta must be an object")
    return CaptureStack(np.stack(frames), patterns, meta)
