"""The coded circle marker field printed on the turntable: where every circle is, what it says.

Every view's pose comes from this field (the paper's "pose-estimation marker field of multiple
circles with binary coded positions", section 3); `reconstruction.markers` finds it in a camera
frame. This module only describes the print: geometry, codes, the SVG to print it at true
scale, its JSON file, and its albedo for the simulator.

Design
------
*Ring-coded circular targets* (after Schneider & Sinnreich's ring-coded targets; Ahn &
Rauh's circular targets). Each marker is a black dot of radius ``dot_radius_mm`` inside a
white gap, surrounded by a code ring from ``ring_inner_mm`` to ``ring_outer_mm`` cut into
``bits`` equal sectors; sector k (world angle ``2πk/bits`` to ``2π(k+1)/bits``,
counter-clockwise from +x about the marker's centre, seen from above) is black when bit k of
the marker's code is 1.

- The dot carries the geometry: its image is (nearly) an ellipse whose centre is found to a
  small fraction of a pixel; the rims of the ring's black sectors, concentric circles of known
  radii, add to it in the final refinement. The ring is read by sampling it in the dot
  ellipse's affine frame, which maps the printed circle to its image up to a rotation, so a
  code is read up to a cyclic shift. Codes are therefore *necklaces*: a code stands for all
  its rotations. The reading direction assumes the camera looks at the printed side from
  above (through a glass table from below, the print must be mirrored).
- Identity: the codes are chosen greedily so that any two of them, under every rotation, differ
  in at least `min_distance` (3) bits, and no code equals a rotation of itself. A reader accepts
  only an exact match: a wrong identity needs three misread sectors, and then must still agree
  with the pose of all the other markers (`reconstruction.markers` rejects identities that a
  RANSAC pose does not explain).
- Coordinates: the paper encodes each circle's world coordinates as two 16-bit floats. A 16-sector
  ring cannot carry 32 bits legibly, so here the code is the circle's identity and indexes the
  table of centres; the centres are placed on values that float16 represents exactly, and the
  JSON file stores, beside them, the two float16 words of each circle (``xy_f16``), so the
  circle's code does stand for its coordinates as two 16-bit floats, without loss.
- Layout: concentric rings of markers on the annulus between the free zone where the object
  stands (radius ``free_radius_mm``) and the table's edge (``table_radius_mm``, the simulator's
  200 mm disc by default), neighbours `pitch_mm` apart, alternate rings staggered by half a
  pitch. Any part of the annulus the object does not hide shows tens of markers, each
  identified on its own, so occlusion only removes markers.

Frames and units: the field's frame is the world frame (turntable centre, z up, table top z = 0),
millimetres. Codes are plain ints, bit k = ``(code >> k) & 1``.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path

import cv2
import numpy as np

from rig.errors import ConfigError

MARKERS_FORMAT = "scanrig.markers/v1"


class MarkerFieldError(ConfigError, ValueError):
    """A marker field is inconsistent (geometry, codes, file); the message says what and where."""


def _rotations(codes: np.ndarray, bits: int) -> np.ndarray:
    """(bits, M) int64: every cyclic rotation of each code (row k = rotated left by k)."""
    c = np.asarray(codes, np.int64)
    mask = (1 << bits) - 1
    k = np.arange(bits, dtype=np.int64)[:, None]
    return ((c << k) | (c >> (bits - k))) & mask


def _popcount(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.uint64)
    return np.unpackbits(x.view(np.uint8).reshape(*x.shape, 8), axis=-1).sum(axis=-1)


@lru_cache(maxsize=8)
def necklace_codebook(bits: int = 16, min_distance: int = 3, min_weight: int = 3) -> tuple[int, ...]:
    """Greedy code set for rotation-invariant rings.

    Candidates are the aperiodic necklaces (smallest rotation of each class) with between
    `min_weight` and ``bits - min_weight`` black sectors, in increasing order; a candidate is
    kept when every rotation of it differs from every rotation of each kept code in at least
    `min_distance` bits.

    Returns
    -------
    tuple of int
        The codes, each the smallest of its rotations.
    """
    if not 4 <= bits <= 20:
        raise MarkerFieldError(f"necklace_codebook: bits = {bits} must lie in [4, 20]")
    n = 1 << bits
    words = np.arange(n, dtype=np.int64)
    rots = _rotations(words, bits)
    canon = rots.min(axis=0)
    aperiodic = np.all(rots[1:] != words[None, :], axis=0)
    weight = _popcount(words)
    keep = aperiodic & (canon == words) & (weight >= min_weight) & (weight <= bits - min_weight)
    # near[w] is True when word w lies within min_distance - 1 bits of a rotation of a kept code.
    near = np.zeros(n, bool)
    ball = words[_popcount(words) < min_distance]     # error patterns of weight < min_distance
    chosen: list[int] = []
    for c in np.flatnonzero(keep):                     # a few thousand candidates, once per size
        r = rots[:, c]
        if near[r].any():
            continue
        chosen.append(int(c))
        near[(r[:, None] ^ ball[None, :]).ravel()] = True
    return tuple(chosen)


@dataclass(frozen=True, eq=False)
class MarkerField:
    """A coded circle marker field on the table (see the module docstring).

    Attributes
    ----------
    centres_mm : (M, 2) float64
        Marker centres (x, y) in the world / table frame, mm; each exactly a float16 value.
    codes : (M,) int64
        Ring code of each marker, bit k black in sector k; marker i has identity i.
    bits : int
        Sectors in the code ring.
    dot_radius_mm, ring_inner_mm, ring_outer_mm : float
        Radius of the black dot and the inner / outer radii of the code ring.
    table_radius_mm : float
        Radius of the printed disc (the turntable top).
    free_radius_mm : float
        Radius of the unprinted centre where the object stands.
    """

    centres_mm: np.ndarray = field(repr=False)
    codes: np.ndarray = field(repr=False)
    bits: int = 16
    dot_radius_mm: float = 4.0
    ring_inner_mm: float = 6.0
    ring_outer_mm: float = 10.0
    table_radius_mm: float = 200.0
    free_radius_mm: float = 90.0
    _labels: np.ndarray | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        c = np.asarray(self.centres_mm, np.float64)
        k = np.asarray(self.codes)
        if c.ndim != 2 or c.shape[1] != 2 or len(c) < 4:
            raise MarkerFieldError(f"MarkerField: centres_mm must be (M, 2) with M >= 4, got shape {c.shape}")
        if not np.all(np.isfinite(c)):
            raise MarkerFieldError("MarkerField: centres_mm contain NaN or infinity")
        if k.shape != (len(c),) or not np.issubdtype(k.dtype, np.integer):
            raise MarkerFieldError(f"MarkerField: codes must be ({len(c)},) integers, got shape {k.shape} "
                                   f"dtype {k.dtype}")
        if not 4 <= self.bits <= 20:
            raise MarkerFieldError(f"MarkerField: bits = {self.bits} must lie in [4, 20]")
        if not 0 < self.dot_radius_mm < self.ring_inner_mm < self.ring_outer_mm:
            raise MarkerFieldError(
                f"MarkerField: radii must satisfy 0 < dot ({self.dot_radius_mm}) < ring inner "
                f"({self.ring_inner_mm}) < ring outer ({self.ring_outer_mm}) mm")
        if not 0 <= self.free_radius_mm < self.table_radius_mm:
            raise MarkerFieldError(f"MarkerField: free_radius_mm {self.free_radius_mm} must lie in "
                                   f"[0, table_radius_mm = {self.table_radius_mm})")
        k = k.astype(np.int64)
        bad = np.flatnonzero((k <= 0) | (k >= (1 << self.bits) - 1))
        if bad.size:
            raise MarkerFieldError(f"MarkerField: marker {bad[0]} has code {k[bad[0]]}, outside "
                                   f"(0, {(1 << self.bits) - 1}) (an all-white or all-black ring)")
        rots = _rotations(k, self.bits)
        periodic = np.flatnonzero(np.any(rots[1:] == k[None, :], axis=0))
        if periodic.size:
            raise MarkerFieldError(f"MarkerField: marker {periodic[0]} has code {k[periodic[0]]:#x}, equal to "
                                   "one of its own rotations (its reading would be ambiguous)")
        canon = rots.min(axis=0)
        _, first, counts = np.unique(canon, return_index=True, return_counts=True)
        if np.any(counts > 1):
            dup = int(np.flatnonzero(canon == canon[first[np.argmax(counts > 1)]])[1])
            raise MarkerFieldError(f"MarkerField: marker {dup} has a code equal to another marker's up to rotation")
        f16 = c.astype(np.float16).astype(np.float64)
        inexact = np.flatnonzero(np.any(f16 != c, axis=1))
        if inexact.size:
            raise MarkerFieldError(f"MarkerField: centre of marker {inexact[0]} {c[inexact[0]].tolist()} is not "
                                   "exactly a pair of float16 values (round it with np.float16)")
        r = np.hypot(c[:, 0], c[:, 1])
        out = np.flatnonzero((r + self.ring_outer_mm > self.table_radius_mm)
                             | (r - self.ring_outer_mm < self.free_radius_mm))
        if out.size:
            raise MarkerFieldError(f"MarkerField: marker {out[0]} at radius {r[out[0]]:.3f} mm does not fit "
                                   f"between the free zone ({self.free_radius_mm} mm) and the table edge "
                                   f"({self.table_radius_mm} mm)")
        d = np.hypot(*(c[:, None, :] - c[None, :, :]).transpose(2, 0, 1))
        np.fill_diagonal(d, np.inf)
        i, j = np.unravel_index(np.argmin(d), d.shape)
        if d[i, j] <= 2.0 * self.ring_outer_mm:
            raise MarkerFieldError(f"MarkerField: markers {i} and {j} are {d[i, j]:.3f} mm apart; their rings "
                                   f"(outer radius {self.ring_outer_mm} mm) overlap")
        c.flags.writeable = False
        k.flags.writeable = False
        object.__setattr__(self, "centres_mm", c)
        object.__setattr__(self, "codes", k)

    def __len__(self) -> int:
        return len(self.codes)

    # -- codes ------------------------------------------------------------------------------

    def min_cyclic_distance(self) -> int:
        """Smallest Hamming distance between any two codes under any rotation."""
        rots = _rotations(self.codes, self.bits)                 # (bits, M)
        x = rots[:, :, None] ^ self.codes[None, None, :]         # (bits, M, M)
        d = _popcount(x).min(axis=0)
        np.fill_diagonal(d, self.bits + 1)
        return int(d.min())

    @cached_property
    def min_spacing_mm(self) -> float:
        """Smallest distance between two marker centres, mm."""
        d = np.hypot(*(self.centres_mm[:, None, :] - self.centres_mm[None, :, :]).transpose(2, 0, 1))
        np.fill_diagonal(d, np.inf)
        return float(d.min())

    @cached_property
    def code_lookup(self) -> np.ndarray:
        """(2**bits,) int32: the marker whose code, under some rotation, is this word; -1 for none."""
        lut = np.full(1 << self.bits, -1, np.int32)
        rots = _rotations(self.codes, self.bits)
        lut[rots.ravel()] = np.tile(np.arange(len(self.codes), dtype=np.int32), self.bits)
        return lut

    def points_world(self) -> np.ndarray:
        """(M, 3) float64 marker centres in the world frame (z = 0), mm."""
        return np.column_stack([self.centres_mm, np.zeros(len(self))])

    def coordinates_f16(self) -> np.ndarray:
        """(M, 2) uint16: each centre's (x, y) as the bits of two IEEE 754 half floats."""
        return self.centres_mm.astype(np.float16).view(np.uint16)

    # -- the print --------------------------------------------------------------------------

    def _label_raster(self) -> tuple[np.ndarray, float]:
        """An int32 raster over the table (1 mm cells) holding 1 + the marker whose ring area
        covers the cell (0 for none), and the cell size; markers never overlap, so one label
        per cell suffices for an exact per-point test afterwards."""
        if self._labels is None:
            cell = 1.0
            n = int(math.ceil(2.0 * self.table_radius_mm / cell)) + 2
            lab = np.zeros((n, n), np.int32)
            px = (self.centres_mm + self.table_radius_mm) / cell
            reach = int(math.ceil(self.ring_outer_mm / cell)) + 2
            for i, (u, v) in enumerate(px):            # one disc per marker, ~100 markers
                cv2.circle(lab, (int(round(u)), int(round(v))), reach, i + 1, -1)
            object.__setattr__(self, "_labels", lab)
        return self._labels, 1.0

    def albedo(self, x: np.ndarray, y: np.ndarray, *, white: float = 0.8, black: float = 0.08) -> np.ndarray:
        """Printed reflectance at table points, exact (no rasterisation of the edges).

        Parameters
        ----------
        x, y : ndarray
            World-frame table coordinates (mm), any one shape.
        white, black : float
            Albedo of the paper and of the ink, in [0, 1].

        Returns
        -------
        float32 ndarray of the inputs' shape.
        """
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        lab, cell = self._label_raster()
        n = lab.shape[0]
        col = np.floor((x + self.table_radius_mm) / cell).astype(np.int64)
        row = np.floor((y + self.table_radius_mm) / cell).astype(np.int64)
        inside = (col >= 0) & (col < n) & (row >= 0) & (row < n)
        idx = np.where(inside, lab[np.clip(row, 0, n - 1), np.clip(col, 0, n - 1)], 0) - 1
        out = np.full(x.shape, white, np.float32)
        m = idx >= 0
        i = idx[m]
        dx = x[m] - self.centres_mm[i, 0]
        dy = y[m] - self.centres_mm[i, 1]
        rho = np.hypot(dx, dy)
        sector = np.floor(np.mod(np.arctan2(dy, dx), 2.0 * np.pi) / (2.0 * np.pi) * self.bits).astype(np.int64)
        sector = np.minimum(sector, self.bits - 1)
        bit = (self.codes[i] >> sector) & 1
        dark = (rho <= self.dot_radius_mm) | ((rho >= self.ring_inner_mm) & (rho <= self.ring_outer_mm) & (bit == 1))
        out[m] = np.where(dark, black, white).astype(np.float32)
        return out

    def to_svg(self, path: str | Path) -> Path:
        """Write the field as an SVG at true scale (1 user unit = 1 mm; width and height in mm).

        The drawing is the table seen from above, +x to the right and +y up, origin at the
        centre; a thin circle marks the table's edge and a cross with a tick towards +x marks
        the origin, to place the print on the turntable.
        """
        R = self.table_radius_mm
        size = 2.0 * R + 2.0
        parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{size:g}mm" height="{size:g}mm" '
                 f'viewBox="{-size / 2:g} {-size / 2:g} {size:g} {size:g}">',
                 f'<title>scanrig marker field: {len(self)} markers, {self.bits}-bit rings</title>',
                 '<g transform="scale(1,-1)">',
                 f'<circle cx="0" cy="0" r="{R:g}" fill="white" stroke="#999" stroke-width="0.2"/>',
                 '<path d="M -5 0 H 5 M 0 -5 V 5 M 5 -1 L 7 0 L 5 1" fill="none" stroke="#999" '
                 'stroke-width="0.3"/>']
        a_in, a_out = self.ring_inner_mm, self.ring_outer_mm
        step = 2.0 * math.pi / self.bits
        for i, ((cx, cy), code) in enumerate(zip(self.centres_mm, self.codes)):
            d = [f'M {cx + self.dot_radius_mm:.4f} {cy:.4f} '
                 f'A {self.dot_radius_mm:g} {self.dot_radius_mm:g} 0 1 1 {cx - self.dot_radius_mm:.4f} {cy:.4f} '
                 f'A {self.dot_radius_mm:g} {self.dot_radius_mm:g} 0 1 1 {cx + self.dot_radius_mm:.4f} {cy:.4f} Z']
            for start, length in _black_runs(int(code), self.bits):
                t0, t1 = start * step, (start + length) * step
                large = 1 if length * step > math.pi else 0
                p = [(cx + a_out * math.cos(t0), cy + a_out * math.sin(t0)),
                     (cx + a_out * math.cos(t1), cy + a_out * math.sin(t1)),
                     (cx + a_in * math.cos(t1), cy + a_in * math.sin(t1)),
                     (cx + a_in * math.cos(t0), cy + a_in * math.sin(t0))]
                d.append(f'M {p[0][0]:.4f} {p[0][1]:.4f} A {a_out:g} {a_out:g} 0 {large} 1 {p[1][0]:.4f} {p[1][1]:.4f} '
                         f'L {p[2][0]:.4f} {p[2][1]:.4f} A {a_in:g} {a_in:g} 0 {large} 0 {p[3][0]:.4f} {p[3][1]:.4f} Z')
            parts.append(f'<path id="m{i}" data-code="{int(code)}" d="{" ".join(d)}" fill="black"/>')
        parts += ["</g>", "</svg>"]
        path = Path(path)
        path.write_text("\n".join(parts) + "\n")
        return path

    # -- files ------------------------------------------------------------------------------

    def to_json(self) -> dict:
        """The field as JSON data (``"format": "scanrig.markers/v1"``)."""
        f16 = self.coordinates_f16()
        return {"format": MARKERS_FORMAT, "units": "mm", "bits": self.bits,
                "dot_radius_mm": self.dot_radius_mm, "ring_inner_mm": self.ring_inner_mm,
                "ring_outer_mm": self.ring_outer_mm, "table_radius_mm": self.table_radius_mm,
                "free_radius_mm": self.free_radius_mm,
                "markers": [{"id": i, "code": int(k), "xy": [float(x), float(y)],
                             "xy_f16": [f"{fx:04x}", f"{fy:04x}"]}
                            for i, (k, (x, y), (fx, fy)) in enumerate(zip(self.codes, self.centres_mm, f16))]}

    @staticmethod
    def from_json(data: dict, source: str = "<data>") -> "MarkerField":
        """The field of `to_json` data; the ``xy_f16`` words must decode to ``xy``."""
        if not isinstance(data, dict) or data.get("format") != MARKERS_FORMAT:
            raise MarkerFieldError(f"{source}: not a marker field (expected format {MARKERS_FORMAT!r})")
        if data.get("units", "mm") != "mm":
            raise MarkerFieldError(f"{source}: units {data.get('units')!r}; only 'mm' is supported")
        try:
            markers = data["markers"]
            ids = [int(m["id"]) for m in markers]
            if ids != list(range(len(markers))):
                raise MarkerFieldError(f"{source}: marker ids must run 0..{len(markers) - 1} in order")
            xy = np.array([[float(v) for v in m["xy"]] for m in markers], np.float64).reshape(-1, 2)
            f16 = np.array([[int(v, 16) for v in m["xy_f16"]] for m in markers], np.uint16).reshape(-1, 2)
            codes = np.array([int(m["code"]) for m in markers], np.int64)
            geometry = {k: float(data[k]) for k in ("dot_radius_mm", "ring_inner_mm", "ring_outer_mm",
                                                    "table_radius_mm", "free_radius_mm")}
            bits = int(data["bits"])
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, MarkerFieldError):
                raise
            raise MarkerFieldError(f"{source}: malformed marker field ({type(e).__name__}: {e})") from None
        decoded = f16.view(np.float16).astype(np.float64)
        wrong = np.flatnonzero(np.any(decoded != xy, axis=1))
        if wrong.size:
            i = int(wrong[0])
            raise MarkerFieldError(f"{source}: marker {i}: xy_f16 decodes to {decoded[i].tolist()}, not xy "
                                   f"{xy[i].tolist()}")
        try:
            return MarkerField(xy, codes, bits, **geometry)
        except MarkerFieldError as e:
            raise MarkerFieldError(f"{source}: {e}") from None

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_json(), indent=1) + "\n")
        return path

    @staticmethod
    def load(path: str | Path) -> "MarkerField":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except OSError as e:
            raise MarkerFieldError(f"{path}: cannot read marker field: {e.strerror}") from None
        except json.JSONDecodeError as e:
            raise MarkerFieldError(f"{path}: not valid JSON: {e}") from None
        return MarkerField.from_json(data, str(path))


def _black_runs(code: int, bits: int) -> list[tuple[int, int]]:
    """(first sector, length) of each run of black sectors, a run may wrap past sector 0."""
    b = [(code >> k) & 1 for k in range(bits)]
    if all(b):
        return [(0, bits)]
    start = b.index(0)                       # begin scanning at a white sector so runs don't split
    runs, k = [], 0
    while k < bits:
        s = (start + k) % bits
        if b[s]:
            n = 0
            while n < bits and b[(s + n) % bits]:
                n += 1
            runs.append((s, n))
            k += n
        else:
            k += 1
    return runs


def make_field(*, table_radius_mm: float = 200.0, free_radius_mm: float = 90.0, pitch_mm: float = 28.5,
               dot_radius_mm: float = 4.0, ring_inner_mm: float = 6.0, ring_outer_mm: float = 10.0,
               bits: int = 16, margin_mm: float = 2.0) -> MarkerField:
    """A field of concentric marker rings between the free zone and the table edge.

    Ring j sits at radius ``free_radius_mm + ring_outer_mm + margin_mm + j * pitch_mm`` (as many
    as fit inside ``table_radius_mm - ring_outer_mm - margin_mm``) and holds
    ``floor(2π r / pitch_mm)`` markers, odd rings turned by half a step; centres are rounded to
    float16 values. Codes come from `necklace_codebook` (minimum cyclic distance 3) in order.
    """
    r0 = free_radius_mm + ring_outer_mm + margin_mm
    r_max = table_radius_mm - ring_outer_mm - margin_mm
    if r0 > r_max:
        raise MarkerFieldError(f"make_field: no ring fits between the free zone ({free_radius_mm} mm) and the "
                               f"table edge ({table_radius_mm} mm) with markers of outer radius {ring_outer_mm} mm")
    radii = r0 + pitch_mm * np.arange(int(math.floor((r_max - r0) / pitch_mm)) + 1)
    pts = []
    for j, r in enumerate(radii):                    # a handful of rings
        n = int(math.floor(2.0 * math.pi * r / pitch_mm))
        a = (np.arange(n) + 0.5 * (j % 2)) * 2.0 * math.pi / n
        pts.append(np.column_stack([r * np.cos(a), r * np.sin(a)]))
    centres = np.vstack(pts).astype(np.float16).astype(np.float64)
    book = necklace_codebook(bits, 3)
    if len(book) < len(centres):
        raise MarkerFieldError(f"make_field: {len(centres)} markers but only {len(book)} {bits}-bit codes at "
                               "cyclic distance 3; use a larger pitch or more bits")
    return MarkerField(centres, np.array(book[:len(centres)], np.int64), bits, dot_radius_mm, ring_inner_mm,
                       ring_outer_mm, table_radius_mm, free_radius_mm)


@lru_cache(maxsize=1)
def standard_field() -> MarkerField:
    """The standard field: `make_field` defaults, for the simulator's 200 mm table with the
    object within 90 mm of the centre."""
    return make_field()


def write_field_svg(path: str | Path, field: MarkerField | None = None) -> Path:
    """Write `field` (default: the standard field) as a true-scale SVG to print (``scanrig markers``)."""
    return (field or standard_field()).to_svg(path)
