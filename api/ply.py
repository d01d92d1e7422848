"""A strict reader of point-cloud PLY files, for checking uploads before they are stored.

open3d reads PLY leniently (a truncated file gives fewer points, a bad header an empty cloud
and a warning), so what reaches the store is checked here first: the header is sane, the
first element is ``vertex`` with float ``x, y, z``, the declared counts fit in the bytes that
follow (a 10^8-vertex header on a small body is refused before anything is read), the body
has exactly the declared size (ascii: the declared number of lines), and every vertex value
is finite (and integral where its type is). Only fixed-size elements are accepted: a point cloud
holds vertices, not faces; the values of other elements are not read.

Format: Paul Bourke, "PLY - Polygon File Format" (ascii 1.0, binary_little_endian 1.0,
binary_big_endian 1.0).
"""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MAX_HEADER_BYTES = 65536
_CHUNK_ROWS = 1 << 20

_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
          "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4",
          "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


class PlyError(ValueError):
    """The file is not an acceptable point-cloud PLY; the message says where."""


@dataclass(frozen=True)
class Element:
    name: str
    count: int
    properties: list[tuple[str, str]]  # (name, numpy type code without byte order)


@dataclass(frozen=True)
class PlyInfo:
    """What a checked PLY holds.

    Attributes
    ----------
    format : str
    vertex_count : int
    properties : list of str, the vertex properties in file order
    bbox_min, bbox_max : list of 3 float, mm (the file's frame)
    header_bytes : int
    """

    format: str
    vertex_count: int
    properties: list[str]
    bbox_min: list[float]
    bbox_max: list[float]
    header_bytes: int


def _parse_header(head: bytes) -> tuple[str, list[Element], int]:
    end = head.find(b"end_header")
    if not head.startswith(b"ply\n") and not head.startswith(b"ply\r\n"):
        raise PlyError("header: the file does not start with the 'ply' magic line")
    if end < 0:
        raise PlyError(f"header: no 'end_header' within the first {MAX_HEADER_BYTES} bytes")
    stop = head.find(b"\n", end)
    if stop < 0:
        raise PlyError("header: 'end_header' is not followed by a newline")
    if head[end:stop].strip() != b"end_header":
        raise PlyError("header: junk after 'end_header'")
    try:
        text = head[:end].decode("ascii")
    except UnicodeDecodeError:
        raise PlyError("header: not ASCII text") from None
    fmt: str | None = None
    elements: list[Element] = []
    for lineno, raw in enumerate(text.splitlines()[1:], start=2):
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        where = f"header line {lineno}"
        if words[0] == "format":
            if len(words) != 3 or words[1] not in _FORMATS or words[2] != "1.0":
                raise PlyError(f"{where}: format must be one of {sorted(_FORMATS)} 1.0, got {raw.strip()!r}")
            if fmt is not None:
                raise PlyError(f"{where}: a second 'format' line")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise PlyError(f"{where}: expected 'element NAME COUNT', got {raw.strip()!r}")
            elements.append(Element(words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise PlyError(f"{where}: property before any element")
            el = elements[-1]
            if len(words) >= 2 and words[1] == "list":
                raise PlyError(f"{where}: element {el.name!r} has a list property; a point cloud "
                               "holds fixed-size elements only (no faces)")
            if len(words) != 3 or words[1] not in _TYPES:
                raise PlyError(f"{where}: expected 'property TYPE NAME' with TYPE in {sorted(set(_TYPES))}, "
                               f"got {raw.strip()!r}")
            if any(words[2] == n for n, _ in el.properties):
                raise PlyError(f"{where}: property {words[2]!r} appears twice in {el.name!r}")
            el.properties.append((words[2], _TYPES[words[1]]))
        else:
            raise PlyError(f"{where}: unknown keyword {words[0]!r}")
    if fmt is None:
        raise PlyError("header: no 'format' line")
    if not elements or elements[0].name != "vertex":
        raise PlyError("header: the first element must be 'vertex'")
    for el in elements:
        if not el.properties:
            raise PlyError(f"header: element {el.name!r} has no properties")
    props = dict(elements[0].properties)
    for axis in "xyz":
        if axis not in props:
            raise PlyError(f"header: vertex has no {axis!r} property")
        if props[axis][0] != "f":
            raise PlyError(f"header: vertex property {axis!r} must be float or double")
    return fmt, elements, stop + 1


def _check_finite(rows: np.ndarray, start: int, names: list[str]) -> None:
    for name in names:
        col = rows[name]
        bad = ~np.isfinite(col)
        if bad.any():
            raise PlyError(f"vertex {start + int(np.argmax(bad))}: property {name!r} is not a finite number")


def check_ply(path: str | Path, max_points: int) -> PlyInfo:
    """Check a point-cloud PLY file completely; raise `PlyError` at the first problem.

    Parameters
    ----------
    path : path of the file.
    max_points : int
        Largest vertex count accepted.

    Returns
    -------
    PlyInfo
    """
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(MAX_HEADER_BYTES)
    fmt, elements, header_bytes = _parse_header(head)
    vertex = elements[0]
    if vertex.count == 0:
        raise PlyError("header: the cloud has no vertices")
    if vertex.count > max_points:
        raise PlyError(f"header: {vertex.count} vertices exceed the limit of {max_points}")
    body = size - header_bytes
    floats = [n for n, t in vertex.properties if t[0] == "f"]
    if fmt == "ascii":
        rows = _read_ascii(path, header_bytes, body, elements)
    else:
        order = _FORMATS[fmt]
        dtypes = [np.dtype([(n, order + t) for n, t in el.properties]) for el in elements]
        need = [el.count * dt.itemsize for el, dt in zip(elements, dtypes)]
        if need[0] > body:
            raise PlyError(f"body: header declares {vertex.count} vertices ({need[0]} bytes) but only "
                           f"{body} bytes follow the header (truncated file or false count)")
        if sum(need) != body:
            raise PlyError(f"body: header declares {sum(need)} bytes of data but {body} follow the header")
        rows = np.memmap(path, dtype=dtypes[0], mode="r", offset=header_bytes, shape=(vertex.count,))
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for start in range(0, vertex.count, _CHUNK_ROWS):
        chunk = np.asarray(rows[start:start + _CHUNK_ROWS])
        _check_finite(chunk, start, floats)
        xyz = np.stack([chunk[a].astype(np.float64) for a in "xyz"], axis=1)
        lo = np.minimum(lo, xyz.min(0))
        hi = np.maximum(hi, xyz.max(0))
    return PlyInfo(fmt, vertex.count, [n for n, _ in vertex.properties], lo.tolist(), hi.tolist(),
                   header_bytes)


def _read_ascii(path: Path, header_bytes: int, body: int, elements: list[Element]) -> np.ndarray:
    vertex = elements[0]
    # The shortest vertex line is one digit per property, separated, with a line end (but
    # the last line may lack it).
    if vertex.count * 2 * len(vertex.properties) - 1 > body:
        raise PlyError(f"body: header declares {vertex.count} vertices but {body} bytes cannot hold "
                       "that many lines (truncated file or false count)")
    with open(path, "rb") as f:
        f.seek(header_bytes)
        data = f.read().rstrip()
    # Line ends located with numpy, not a list of lines: memory stays a small multiple of the
    # (size-limited) body.
    ends = np.flatnonzero(np.frombuffer(data, np.uint8) == 10)
    total = sum(el.count for el in elements)
    if len(ends) + 1 != total:
        raise PlyError(f"body: header declares {total} data lines but the body has {len(ends) + 1}")
    block = data[:ends[vertex.count - 1]] if vertex.count < total else data
    try:
        values = np.loadtxt(io.BytesIO(block), dtype=np.float64, ndmin=2, comments=None)
    except ValueError as e:
        raise PlyError(f"body: vertex lines: {e}") from None
    if values.shape != (vertex.count, len(vertex.properties)):
        raise PlyError(f"body: vertex lines hold {values.shape[0]} x {values.shape[1]} values, expected "
                       f"{vertex.count} x {len(vertex.properties)} (blank or broken lines)")
    dtype = np.dtype([(n, t) for n, t in vertex.properties])
    rows = np.empty(vertex.count, dtype)
    for k, (name, t) in enumerate(vertex.properties):
        col = values[:, k]
        if t[0] in "iu":
            info = np.iinfo(t)
            bad = ~((col == np.round(col)) & (col >= info.min) & (col <= info.max))
            if bad.any():
                raise PlyError(f"vertex {int(np.argmax(bad))}: property {name!r} is not a {t} integer")
        rows[name] = col
    return rows


def read_ply_points(path: str | Path, max_points: int) -> np.ndarray:
    """The vertices of a checked PLY file as an (n, 3) float64 array (file units, mm)."""
    info = check_ply(path, max_points)
    with open(path, "rb") as f:
        head = f.read(MAX_HEADER_BYTES)
    fmt, elements, header_bytes = _parse_header(head)
    if fmt == "ascii":
        rows = _read_ascii(Path(path), header_bytes, Path(path).stat().st_size - header_bytes, elements)
    else:
        dtype = np.dtype([(n, _FORMATS[fmt] + t) for n, t in elements[0].properties])
        rows = np.fromfile(path, dtype=dtype, count=info.vertex_count, offset=header_bytes)
    return np.stack([rows[a].astype(np.float64) for a in "xyz"], axis=1)
