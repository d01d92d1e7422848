"""Joint hierarchy and forward kinematics of a procedural figure.

A figure's skeleton is a tree of joints given by their rest positions (mm, world frame) and
their parents. Every joint frame is aligned with the world axes at rest, so a joint's local
rotation is expressed in the world axes of the rest pose, at that joint. A local rotation at
joint ``j`` turns everything that hangs from ``j`` (its child bones and the body parts
attached to ``j``) about ``j``.

Forward kinematics (the usual linear chain, e.g. Craig, *Introduction to Robotics*, ch. 3)::

    G[root] = R[root]
    G[j]    = G[parent(j)] @ R[j]
    p[root] = rest[root]
    p[j]    = p[parent(j)] + G[parent(j)] @ (rest[j] - rest[parent(j)])

so the bone ``parent(j) -> j`` keeps its rest length and is turned by ``G[parent(j)]``.
Joint angles are XYZ Euler angles, extrinsic, in radians: ``R = Rz(rz) @ Ry(ry) @ Rx(rx)``
(``scipy.spatial.transform.Rotation.from_euler("xyz", (rx, ry, rz))``).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from sim.figures.errors import FigureError


@dataclass(frozen=True)
class JointTree:
    """A joint hierarchy at rest.

    Attributes
    ----------
    names : tuple of str
        Joint names, length J, unique. Parents come before their children.
    parents : ndarray, shape (J,), int
        Index of each joint's parent, -1 for the root (exactly one).
    rest : ndarray, shape (J, 3), float64
        Rest positions in mm, world frame.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    rest: np.ndarray

    def __post_init__(self) -> None:
        j = len(self.names)
        if len(set(self.names)) != j:
            raise FigureError(f"joint names are not unique: {self.names}")
        if self.parents.shape != (j,) or self.rest.shape != (j, 3):
            raise FigureError(
                f"joint tree: {j} names but parents {self.parents.shape}, rest {self.rest.shape}"
            )
        roots = np.flatnonzero(self.parents < 0)
        if roots.size != 1:
            raise FigureError(f"joint tree needs exactly one root, has {roots.size}")
        for i, p in enumerate(self.parents):
            if p >= i and p >= 0:
                raise FigureError(
                    f"joint {self.names[i]!r}: parent {self.names[p]!r} must come before it"
                )

    @property
    def root(self) -> int:
        """Index of the root joint."""
        return int(np.flatnonzero(self.parents < 0)[0])

    @property
    def bones(self) -> list[tuple[int, int]]:
        """(parent, child) index pairs, one per non-root joint."""
        return [(int(p), i) for i, p in enumerate(self.parents) if p >= 0]

    def index(self, name: str) -> int:
        """Index of the joint called ``name``; raises FigureError naming the known joints."""
        try:
            return self.names.index(name)
        except ValueError:
            raise FigureError(
                f"unknown joint {name!r}; joints are {', '.join(self.names)}"
            ) from None

    def children(self, j: int) -> list[int]:
        """Indices of the joints whose parent is ``j``."""
        return [int(i) for i in np.flatnonzero(self.parents == j)]

    def descendants(self, j: int) -> np.ndarray:
        """Boolean mask (J,) of the joints strictly below ``j``."""
        below = np.zeros(len(self.names), dtype=bool)
        for i in range(j + 1, len(self.names)):
            p = self.parents[i]
            below[i] = p == j or (p >= 0 and below[p])
        return below

    def rotations_from_angles(self, angles: Mapping[str, Sequence[float]]) -> np.ndarray:
        """Local rotation matrices from joint angles.

        Parameters
        ----------
        angles : mapping joint name -> (rx, ry, rz)
            XYZ extrinsic Euler angles in radians, in the joint's rest frame (world axes).
            Joints that are not named keep their rest orientation.

        Returns
        -------
        ndarray, shape (J, 3, 3), float64
            Local rotations relative to rest.
        """
        local = np.tile(np.eye(3), (len(self.names), 1, 1))
        for name, value in angles.items():
            j = self.index(name)
            euler = np.asarray(value, dtype=float)
            if euler.shape != (3,) or not np.all(np.isfinite(euler)):
                raise FigureError(
                    f"joint {name!r}: angles must be three finite radians (rx, ry, rz), got {value!r}"
                )
            if not self.children(j):
                raise FigureError(f"joint {name!r} is an end: it has no bone to turn")
            local[j] = Rotation.from_euler("xyz", euler).as_matrix()
        return local

    def forward_kinematics(self, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posed joint positions and global rotations.

        Parameters
        ----------
        local : ndarray, shape (J, 3, 3)
            Local rotations relative to rest (see module docstring).

        Returns
        -------
        positions : ndarray, shape (J, 3), float64
            Posed joint positions, mm, in the frame of the rest positions.
        global_rotations : ndarray, shape (J, 3, 3), float64
            Rotation of each joint frame relative to rest.
        """
        n = len(self.names)
        if local.shape != (n, 3, 3):
            raise FigureError(f"local rotations must have shape ({n}, 3, 3), got {local.shape}")
        pos = np.empty((n, 3))
        rot = np.empty((n, 3, 3))
        for j in range(n):  # a handful of joints, parents first
            p = self.parents[j]
            if p < 0:
                rot[j] = local[j]
                pos[j] = self.rest[j]
            else:
                rot[j] = rot[p] @ local[j]
                pos[j] = pos[p] + rot[p] @ (self.rest[j] - self.rest[p])
        return pos, rot
