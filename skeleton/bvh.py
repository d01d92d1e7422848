"""Biovision Hierarchy (BVH) motion files: read and write.

A BVH file is a joint hierarchy (each joint's offset from its parent in the rest pose and its
channels) followed by one line of channel values per frame. Rotation channels are Euler
angles in degrees, applied in the order listed: ``Zrotation Yrotation Xrotation`` means
``R = Rz · Ry · Rx`` acting on column vectors, i.e. scipy's intrinsic ``"ZYX"``. End sites
become joints without channels, so every bone, the last of each chain included, has a child
position.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from skeleton.errors import SkeletonError

_AXES = {"Xrotation": "X", "Yrotation": "Y", "Zrotation": "Z"}
_POS = {"Xposition": 0, "Yposition": 1, "Zposition": 2}


class BvhError(SkeletonError):
    """A BVH file is malformed; the message gives the line."""


@dataclass
class BvhMotion:
    """A BVH file's content.

    Attributes
    ----------
    names : list of str
        Joint names; end sites are named ``<parent>_end``.
    parents : (J,) int ndarray
        Parent index, -1 for the root.
    offsets : (J, 3) float ndarray
        Rest offset from the parent, file units.
    channels : list of list of str
        Channel names per joint (empty for end sites).
    frames : (F, C) float ndarray
        Channel values per frame, in file order.
    frame_time : float
        Seconds per frame.
    """

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[list[str]]
    frames: np.ndarray
    frame_time: float

    @property
    def n_frames(self) -> int:
        return self.frames.shape[0]

    def _columns(self) -> list[np.ndarray]:
        start, cols = 0, []
        for ch in self.channels:
            cols.append(np.arange(start, start + len(ch)))
            start += len(ch)
        return cols

    def local_rotations(self) -> np.ndarray:
        """(F, J, 3, 3) rotation of each joint relative to its parent, per frame."""
        F, J = self.n_frames, len(self.names)
        out = np.broadcast_to(np.eye(3), (F, J, 3, 3)).copy()
        for j, (ch, cols) in enumerate(zip(self.channels, self._columns())):
            rot = [(c, k) for c, k in zip(ch, cols) if c in _AXES]
            if rot:
                order = "".join(_AXES[c] for c, _ in rot)
                angles = self.frames[:, [k for _, k in rot]]
                out[:, j] = Rotation.from_euler(order, angles, degrees=True).as_matrix()
        return out

    def root_positions(self) -> np.ndarray:
        """(F, 3) position channels of the root (its offset where it has none)."""
        root = int(np.flatnonzero(self.parents < 0)[0])
        pos = np.broadcast_to(self.offsets[root], (self.n_frames, 3)).copy()
        for c, k in zip(self.channels[root], self._columns()[root]):
            if c in _POS:
                pos[:, _POS[c]] = self.frames[:, k]
        return pos

    def global_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics: (F, J, 3) joint positions and (F, J, 3, 3) global rotations."""
        local = self.local_rotations()
        F, J = local.shape[:2]
        G = np.empty_like(local)
        P = np.empty((F, J, 3))
        root_pos = self.root_positions()
        for j in range(J):  # parents precede children in a BVH file
            p = self.parents[j]
            if p < 0:
                G[:, j] = local[:, j]
                P[:, j] = root_pos
            else:
                G[:, j] = G[:, p] @ local[:, j]
                P[:, j] = P[:, p] + np.einsum("fij,j->fi", G[:, p], self.offsets[j])
        return P, G

    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions with every rotation zero and the root at its offset."""
        P = np.zeros((len(self.names), 3))
        for j, p in enumerate(self.parents):
            P[j] = self.offsets[j] if p < 0 else P[p] + self.offsets[j]
        return P


def read_bvh(path: str | Path) -> BvhMotion:
    """Parse a BVH file. Raises `BvhError` naming the line of the first problem."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise BvhError(f"{path}: cannot read: {e}") from None
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    stack: list[int] = []
    pending: int | None = None
    i = 0

    def fail(msg: str) -> BvhError:
        return BvhError(f"{path}:{i + 1}: {msg}")

    while i < len(lines):
        tok = lines[i].split()
        if not tok:
            i += 1
            continue
        head = tok[0]
        if head == "HIERARCHY":
            pass
        elif head in ("ROOT", "JOINT") or (head == "End" and tok[1:2] == ["Site"]):
            if head == "ROOT" and stack:
                raise fail("ROOT inside a joint")
            if head != "ROOT" and not stack:
                raise fail(f"{head} outside any joint")
            if head != "End" and len(tok) < 2:
                raise fail(f"{head} without a name")
            name = tok[1] if head != "End" else f"{names[stack[-1]]}_end"
            names.append(name)
            parents.append(stack[-1] if stack else -1)
            offsets.append([0.0, 0.0, 0.0])
            channels.append([])
            pending = len(names) - 1
        elif head == "{":
            if pending is None:
                raise fail("'{' without a joint")
            stack.append(pending)
            pending = None
        elif head == "}":
            if not stack:
                raise fail("unbalanced '}'")
            stack.pop()
        elif head == "OFFSET":
            if not stack or len(tok) != 4:
                raise fail("OFFSET needs three numbers inside a joint")
            try:
                offsets[stack[-1]] = [float(v) for v in tok[1:]]
            except ValueError:
                raise fail(f"OFFSET values are not numbers: {tok[1:]}") from None
        elif head == "CHANNELS":
            if not stack:
                raise fail("CHANNELS outside a joint")
            n = int(tok[1]) if tok[1:2] and re.fullmatch(r"[0-9]+", tok[1]) else -1
            ch = tok[2:]
            if n != len(ch) or any(c not in _AXES and c not in _POS for c in ch):
                raise fail(f"bad CHANNELS line: {' '.join(tok)}")
            channels[stack[-1]] = ch
        elif head == "MOTION":
            break
        else:
            raise fail(f"unexpected {head!r} in the hierarchy")
        i += 1
    if stack or not names:
        raise fail("hierarchy ends inside a joint or is empty")
    if i >= len(lines):
        raise fail("no MOTION section")
    try:
        n_frames = int(re.match(r"Frames:\s*(\d+)", lines[i + 1].strip()).group(1))
        frame_time = float(re.match(r"Frame Time:\s*([-+0-9.eE]+)", lines[i + 2].strip()).group(1))
    except (AttributeError, IndexError, ValueError):
        raise BvhError(f"{path}:{i + 2}: expected 'Frames: N' and 'Frame Time: T'") from None
    n_ch = sum(len(c) for c in channels)
    body = [ln for ln in lines[i + 3:] if ln.strip()]
    if len(body) < n_frames:
        raise BvhError(f"{path}: {n_frames} frames announced, {len(body)} present")
    try:
        frames = np.array([[float(v) for v in ln.split()] for ln in body[:n_frames]], float)
    except ValueError as e:
        raise BvhError(f"{path}: a frame line holds a non-number ({e})") from None
    if frames.shape != (n_frames, n_ch):
        raise BvhError(f"{path}: frames have {frames.shape[1] if frames.ndim == 2 else '?'} "
                       f"values, the hierarchy declares {n_ch} channels")
    if not np.isfinite(frames).all():
        raise BvhError(f"{path}: frames contain NaN or infinite values")
    return BvhMotion(names, np.array(parents), np.array(offsets, float), channels, frames, frame_time)


def write_bvh(motion: BvhMotion, path: str | Path, precision: int = 5) -> None:
    """Write `motion` as a BVH file (joints named ``*_end`` without channels as End Sites)."""
    children: dict[int, list[int]] = {}
    for j, p in enumerate(motion.parents):
        children.setdefault(int(p), []).append(j)
    out: list[str] = ["HIERARCHY"]
    fmt = f"{{:.{precision}f}}"
    order: list[int] = []  # joints in the order the file lists them: frame columns follow it

    def emit(j: int, depth: int) -> None:
        order.append(j)
        pad = "\t" * depth
        is_end = not motion.channels[j] and not children.get(j)
        if motion.parents[j] < 0:
            out.append(f"{pad}ROOT {motion.names[j]}")
        elif is_end:
            out.append(f"{pad}End Site")
        else:
            out.append(f"{pad}JOINT {motion.names[j]}")
        out.append(pad + "{")
        out.append(f"{pad}\tOFFSET " + " ".join(fmt.format(v) for v in motion.offsets[j]))
        if not is_end:
            out.append(f"{pad}\tCHANNELS {len(motion.channels[j])} " + " ".join(motion.channels[j]))
        for c in children.get(j, []):
            emit(c, depth + 1)
        out.append(pad + "}")

    for r in children.get(-1, []):
        emit(r, 0)
    out += ["MOTION", f"Frames: {motion.n_frames}", f"Frame Time: {motion.frame_time:.7f}"]
    cols = motion._columns()
    frames = motion.frames[:, np.concatenate([cols[j] for j in order]).astype(int)]
    out += [" ".join(fmt.format(v) for v in row) for row in frames]
    Path(path).write_text("\n".join(out) + "\n")


def motion_from_rotations(names: list[str], parents: np.ndarray, offsets: np.ndarray,
                          local: np.ndarray, root_positions: np.ndarray,
                          frame_time: float) -> BvhMotion:
    """A BVH motion with ``Xposition Yposition Zposition`` on the root and ``Zrotation
    Yrotation Xrotation`` on every joint that has children, from (F, J, 3, 3) local rotations."""
    has_child = np.zeros(len(names), bool)
    for p in parents:
        if p >= 0:
            has_child[p] = True
    channels, cols = [], []
    for j in range(len(names)):
        ch = []
        if parents[j] < 0:
            ch += ["Xposition", "Yposition", "Zposition"]
            cols.append(root_positions)
        if has_child[j]:
            ch += ["Zrotation", "Yrotation", "Xrotation"]
            cols.append(Rotation.from_matrix(local[:, j]).as_euler("ZYX", degrees=True))
        channels.append(ch)
    frames = np.concatenate(cols, axis=1) if cols else np.zeros((len(local), 0))
    return BvhMotion(list(names), np.asarray(parents), np.asarray(offsets, float), channels,
                     frames, frame_time)
