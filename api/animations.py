"""Animation files at the service's edge: BVH and glTF binary, checked, described, loaded.

An ``animation`` artefact is a keyframed skeletal motion, uploaded as BVH text or as a glTF 2.0
binary (``.glb``) with a skin and at least one animation; a transfer job writes its BVH results
as ``animation`` artefacts too. The format is found from the content (``HIERARCHY`` / the glb
magic ``glTF``); a name whose suffix says otherwise (a PNG or a BVH named ``.glb``) is refused.

What an upload must be before it is stored (`check_animation`; every refusal is an
`InvalidInput` naming the file, and the line for BVH):

- BVH: UTF-8 text that `skeleton.bvh.read_bvh` parses (hierarchy, ``CHANNELS`` counts, the
  ``MOTION`` header); exactly ``Frames`` frame lines, each with as many values as the
  hierarchy declares channels, every value (offsets too) a finite number; a frame time in
  (0, 1] s; at least one bone of nonzero length; at most `Settings.max_animation_joints` joints
  and `Settings.max_animation_frames` frames.
- glb: the binary framing (12-byte header, version 2, declared length = file size, a JSON
  chunk first, an optional BIN chunk, both inside the file); one buffer, the embedded BIN chunk
  (a buffer URI would make the service read a path named by the upload, so none is accepted);
  a skin (`skeleton.gltf` reads skin animations: node animations without a skin are refused)
  and at least one animation, each read completely by `skeleton.gltf.read_gltf_animation`
  (accessors inside the buffer, finite keys); the same joint and frame limits.
- Both: joints × keyframes at most `Settings.max_animation_joint_frames` (a transfer holds a
  rotation per joint and frame).

``.gltf`` JSON with side files is not accepted: upload the ``.glb``.

Metadata kept with the artefact (`bvh_meta`, `glb_meta`): ``format`` ("bvh" | "glb"),
``joints`` (BVH: entries with channels or children, so end sites are not counted; glb: joints
of the skin),
``frames`` (keyframes of the first clip), ``duration_s`` (last key time − first),
``fps`` (1 / frame time for BVH; keys per second of the first clip for glb) and, for glb,
``clips`` (per animation: index, name, frames, duration_s).
"""
from __future__ import annotations

import contextlib
import os
import re
import struct
import tempfile
from pathlib import Path
from typing import Iterator

import numpy as np

from api.errors import InvalidInput
from api.settings import Settings

_GLB_MAGIC = b"glTF"
_JSON_CHUNK, _BIN_CHUNK = 0x4E4F534A, 0x004E4942


def _bad(message: str, field: str = "body") -> InvalidInput:
    return InvalidInput(message, field, "invalid_animation")


def sniff_format(path: Path, name: str) -> str:
    """"bvh" or "glb" from the first bytes; `InvalidInput` if neither or if `name`'s suffix
    names another format."""
    with open(path, "rb") as f:
        head = f.read(64)
    suffix = Path(name).suffix.lower()
    if head.startswith(_GLB_MAGIC):
        found = "glb"
    elif head.lstrip(b" \t\r\n").startswith(b"HIERARCHY"):
        found = "bvh"
    else:
        hint = ("; .gltf JSON with side files is not accepted: upload the .glb"
                if suffix == ".gltf" or head.lstrip().startswith(b"{") else "")
        raise _bad(f"{name}: neither a BVH file (starts with HIERARCHY) nor a glTF binary "
                   f"(starts with 'glTF'); it starts with {head[:8]!r}{hint}")
    said = {".bvh": "bvh", ".glb": "glb", ".gltf": "gltf"}.get(suffix)
    if said is not None and said != found:
        raise _bad(f"{name}: named .{said} but the content is a "
                   f"{'glTF binary (.glb)' if found == 'glb' else 'BVH file'}")
    return found


def check_animation(path: Path, name: str, settings: Settings) -> dict:
    """Check an uploaded animation file (module docstring); its metadata."""
    fmt = sniff_format(path, name)
    return check_bvh(path, name, settings) if fmt == "bvh" else check_glb(path, name, settings)


# -- BVH --------------------------------------------------------------------------------------

def _channel_count(lines: list[str]) -> tuple[int, int]:
    """Channels declared before ``MOTION`` (-1 when a CHANNELS line has no count in ASCII
    digits) and the index of the ``MOTION`` line."""
    n = 0
    for i, ln in enumerate(lines):
        tok = ln.split()
        if tok[:1] == ["MOTION"]:
            return n, i
        if tok[:1] == ["CHANNELS"]:
            if not (tok[1:2] and re.fullmatch(r"[0-9]+", tok[1])):
                n = -1
            elif n >= 0:
                n += int(tok[1])
    return n, len(lines)


def _frame_problem(lines: list[str], name: str) -> str | None:
    """The first frame line that is not `n` finite numbers, as 'name:LINE: what'; also a
    frame count that disagrees with the lines present. None when the frames are sound."""
    n_ch, motion = _channel_count(lines)
    header = re.match(r"Frames:\s*(\d+)\s*$", lines[motion + 1].strip()) if motion + 1 < len(lines) else None
    if header is None or n_ch < 0:
        return None  # read_bvh names the MOTION header or the CHANNELS problem itself
    announced = int(header.group(1))
    rows = [(k, ln) for k, ln in enumerate(lines[motion + 3:], start=motion + 4) if ln.strip()]
    for count, (line_no, ln) in enumerate(rows):
        if count == announced:
            return f"{name}:{line_no}: 'Frames: {announced}' but frame lines go on past it"
        values = ln.split()
        if len(values) != n_ch:
            return (f"{name}:{line_no}: frame {count} has {len(values)} values, the hierarchy "
                    f"declares {n_ch} channels")
        try:
            nums = np.array(values, dtype=float)
        except ValueError:
            bad = next(v for v in values if not _is_float(v))
            return f"{name}:{line_no}: frame {count} holds {bad!r}, not a number"
        if not np.isfinite(nums).all():
            col = int(np.flatnonzero(~np.isfinite(nums))[0])
            return f"{name}:{line_no}: frame {count}, value {col + 1} is {values[col]} (not finite)"
    if len(rows) < announced:
        return (f"{name}:{len(lines)}: 'Frames: {announced}' but only {len(rows)} frame lines "
                "follow (truncated file?)")
    return None


def _is_float(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def check_bvh(path: Path, name: str, settings: Settings) -> dict:
    """Check a BVH file completely; its metadata (`bvh_meta`)."""
    from skeleton.bvh import BvhError, read_bvh

    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise _bad(f"{name}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    lines = text.splitlines()
    # Frame lines first: read_bvh reports those without a line number.
    problem = _frame_problem(lines, name)
    if problem:
        raise _bad(problem)
    try:
        motion = read_bvh(path)
    except BvhError as e:
        raise _bad(str(e).replace(str(path), name)) from None
    if len(motion.names) > settings.max_animation_joints:
        raise _bad(f"{name}: {len(motion.names)} joints and end sites exceed the limit of "
                   f"{settings.max_animation_joints}")
    if motion.n_frames == 0:
        raise _bad(f"{name}: 'Frames: 0': the motion has no frame")
    if motion.n_frames > settings.max_animation_frames:
        raise _bad(f"{name}: {motion.n_frames} frames exceed the limit of {settings.max_animation_frames}")
    if len(motion.names) * motion.n_frames > settings.max_animation_joint_frames:
        raise _bad(f"{name}: {len(motion.names)} joints (end sites included) × {motion.n_frames} frames "
                   f"exceed the limit of {settings.max_animation_joint_frames}")
    if not np.isfinite(motion.offsets).all():
        j = int(np.flatnonzero(~np.isfinite(motion.offsets).all(axis=1))[0])
        raise _bad(f"{name}: OFFSET of joint {motion.names[j]!r} is not finite")
    if not (np.isfinite(motion.frame_time) and 0 < motion.frame_time <= 1):
        raise _bad(f"{name}: Frame Time {motion.frame_time} s is not in (0, 1]")
    if not (np.linalg.norm(motion.offsets[motion.parents >= 0], axis=1) > 0).any():
        raise _bad(f"{name}: every bone has zero length; there is nothing to animate")
    return bvh_meta(motion)


def bvh_meta(motion) -> dict:
    """Metadata of a `skeleton.bvh.BvhMotion` (module docstring). End sites are the entries
    without channels or children."""
    has_child = np.zeros(len(motion.names), bool)
    has_child[motion.parents[motion.parents >= 0]] = True
    joints = sum(1 for j, ch in enumerate(motion.channels) if ch or has_child[j])
    return {"format": "bvh", "joints": int(joints), "frames": int(motion.n_frames),
            "duration_s": float((motion.n_frames - 1) * motion.frame_time),
            "fps": float(1.0 / motion.frame_time)}


# -- glTF binary ------------------------------------------------------------------------------

def _glb_chunks(data: bytes, name: str) -> None:
    """Check the glb framing (glTF 2.0 spec, section 4.4 'GLB File Format Specification')."""
    if len(data) < 20:
        raise _bad(f"{name}: {len(data)} bytes cannot hold a glb header and a JSON chunk")
    _, version, length = struct.unpack_from("<4sII", data, 0)  # the magic was sniffed
    if version != 2:
        raise _bad(f"{name}: glb version {version}; only glTF 2.0 is read")
    if length != len(data):
        raise _bad(f"{name}: header declares {length} bytes but the file has {len(data)} (truncated?)")
    offset, chunk = 12, 0
    while offset < len(data):
        if offset + 8 > len(data):
            raise _bad(f"{name}: chunk {chunk} header at byte {offset} runs past the end")
        size, ctype = struct.unpack_from("<II", data, offset)
        if offset + 8 + size > len(data):
            raise _bad(f"{name}: chunk {chunk} ({size} bytes at byte {offset}) runs past the end")
        if chunk == 0 and ctype != _JSON_CHUNK:
            raise _bad(f"{name}: the first chunk is not JSON")
        if chunk == 1 and ctype != _BIN_CHUNK:
            raise _bad(f"{name}: the second chunk is not BIN")
        offset += 8 + size
        chunk += 1


@contextlib.contextmanager
def glb_path(path: Path, tmp_dir: Path) -> Iterator[Path]:
    """`path` under a ``.glb`` name (a symbolic link in `tmp_dir`): `skeleton.gltf` and
    pygltflib choose the binary reader by suffix, and store files have none."""
    with tempfile.TemporaryDirectory(dir=tmp_dir, prefix="glb-") as d:
        link = Path(d) / "animation.glb"
        os.symlink(Path(path).resolve(), link)
        yield link


def check_glb(path: Path, name: str, settings: Settings) -> dict:
    """Check a glTF binary completely; its metadata (`glb_meta`). The readers get a ``.glb``
    link to `path` made beside it (uploads wait in the store's tmp dir)."""
    import pygltflib

    data = path.read_bytes()
    _glb_chunks(data, name)
    try:
        gltf = pygltflib.GLTF2.load_from_bytes(data)
    except (ValueError, TypeError, KeyError, AttributeError, IndexError, RecursionError, struct.error) as e:
        raise _bad(f"{name}: the JSON chunk is not a glTF document: {type(e).__name__}: {e}") from None
    if gltf is None or getattr(gltf.asset, "version", None) != "2.0":
        raise _bad(f"{name}: asset.version is not '2.0'")
    if len(gltf.buffers) != 1 or gltf.buffers[0].uri is not None or gltf.binary_blob() is None:
        raise _bad(f"{name}: must hold one buffer, the embedded BIN chunk (no buffer URIs)")
    if not gltf.skins:
        raise _bad(f"{name}: has no skin; only skin animations can be transferred")
    if not gltf.animations:
        raise _bad(f"{name}: has no animation")
    joints = len(gltf.skins[0].joints)
    if joints > settings.max_animation_joints:
        raise _bad(f"{name}: skin has {joints} joints, over the limit of {settings.max_animation_joints}")
    for i, anim in enumerate(gltf.animations):
        inputs = {s.input for s in anim.samplers}
        counts = [gltf.accessors[k].count if isinstance(k, int) and 0 <= k < len(gltf.accessors) else None
                  for k in inputs]
        if not all(isinstance(n, int) for n in counts):
            raise _bad(f"{name}: animation {i}: a sampler input accessor is missing")
        # The clip is read at the union of its key times: at most this many.
        keys = sum(counts)
        if max(counts, default=0) > settings.max_animation_frames:
            raise _bad(f"{name}: animation {i}: {max(counts)} keys exceed the limit of "
                       f"{settings.max_animation_frames} frames")
        if keys * joints > settings.max_animation_joint_frames:
            raise _bad(f"{name}: animation {i}: {joints} joints × up to {keys} keys exceed the limit of "
                       f"{settings.max_animation_joint_frames}")
    return glb_meta(path, name, gltf, path.parent)


def glb_meta(path: Path, name: str, gltf, tmp_dir: Path) -> dict:
    """Read every animation of a checked glb (so each is known to load) and describe them."""
    from skeleton.errors import SkeletonError
    from skeleton.gltf import read_gltf_animation

    clips = []
    with glb_path(path, tmp_dir) as link:
        for i, anim in enumerate(gltf.animations):
            try:
                a = read_gltf_animation(link, i)
            except (SkeletonError, ValueError, IndexError, KeyError, TypeError, AttributeError) as e:
                # A hostile file can break the reader in many ways (an accessor past the
                # buffer, a bad component type): each is a refusal naming the clip.
                raise _bad(f"{name}: animation {i} ({anim.name!r}) cannot be read: "
                           f"{type(e).__name__}: {e}") from None
            if not (np.isfinite(a.rotations).all() and np.isfinite(a.root).all() and np.isfinite(a.rest).all()):
                raise _bad(f"{name}: animation {i} ({anim.name!r}) has non-finite keys or bind pose")
            clips.append({"index": i, "name": anim.name, "frames": int(a.n_frames),
                          "duration_s": float(a.times[-1] - a.times[0])})
    first = clips[0]
    fps = (first["frames"] - 1) / first["duration_s"] if first["duration_s"] > 0 else 0.0
    return {"format": "glb", "joints": len(gltf.skins[0].joints), "frames": first["frames"],
            "duration_s": first["duration_s"], "fps": float(fps), "clips": clips}


def load_animation_artefact(path: Path, meta: dict, clip: int | str | None, tmp_dir: Path):
    """The `skeleton.animation.Animation` of a stored animation artefact (world frame, mm).

    BVH files are taken as CMU units (× 10 mm), glb as metres; the transfer scales the source
    to the target's height, so the unit only matters for the root path's proportion, which the
    same scale keeps. `clip` (glb: index or name; BVH: None or 0) picks the clip.
    """
    from skeleton.animation import Animation
    from skeleton.bvh import read_bvh
    from skeleton.gltf import read_gltf_animation

    if meta.get("format") == "bvh":
        if clip not in (None, 0):
            raise ValueError(f"clip {clip!r}: a BVH file holds one clip (0)")
        return Animation.from_bvh(read_bvh(path))
    names = [c["name"] for c in meta.get("clips", [])]
    which = 0 if clip is None else clip
    if isinstance(which, int) and not 0 <= which < len(names):
        raise ValueError(f"clip {which}: the glb has {len(names)} animations (0-{len(names) - 1})")
    if isinstance(which, str) and which not in names:
        raise ValueError(f"clip {which!r}: the glb's animations are {names}")
    with glb_path(path, tmp_dir) as link:
        return read_gltf_animation(link, which)

