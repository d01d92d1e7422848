"""Keyframed skeletal animation in the world frame (mm, z up), with quaternion keys.

An `Animation` stores, per keyframe, every joint's *global* rotation relative to the rest
pose: the bone from joint j to its child c points along ``G_j(t) (rest_c − rest_j)`` at time t.
Global keys make transfer simple (a target bone copies the global rotation of the source bone
it is mapped onto) and are what BVH and glTF local keys turn into by forward kinematics.
Between keys rotations are interpolated by slerp and the root position linearly, as BVH and
glTF's LINEAR sampler do.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from skeleton.bvh import BvhMotion

#: BVH and glTF are y up; the world is z up. Rx(+90°) takes y to z.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass
class Animation:
    """A skeleton's motion.

    Attributes
    ----------
    names : list of str
        Joint names.
    parents : (J,) int ndarray
        Parent of each joint (-1 for the root); parents precede children.
    rest : (J, 3) float ndarray
        Joint positions in the rest pose, world frame, mm.
    rotations : (F, J, 4) float ndarray
        Global rotation of each joint relative to rest per keyframe, quaternions (x, y, z, w).
    root : (F, 3) float ndarray
        Root joint position per keyframe, mm.
    times : (F,) float ndarray
        Keyframe times, seconds, increasing.
    """

    names: list[str]
    parents: np.ndarray
    rest: np.ndarray
    rotations: np.ndarray
    root: np.ndarray
    times: np.ndarray

    def __post_init__(self) -> None:
        F, J = self.rotations.shape[:2]
        if self.rest.shape != (J, 3) or self.root.shape != (F, 3) or self.times.shape != (F,):
            raise ValueError(f"animation arrays disagree: rest {self.rest.shape}, rotations "
                             f"{self.rotations.shape}, root {self.root.shape}, times {self.times.shape}")
        if F > 1 and not np.all(np.diff(self.times) > 0):
            raise ValueError("animation keyframe times must increase strictly")
        if any(p >= j for j, p in enumerate(self.parents)):
            raise ValueError("animation joints must be listed parents first")

    @property
    def n_frames(self) -> int:
        return self.rotations.shape[0]

    @property
    def root_joint(self) -> int:
        return int(np.flatnonzero(self.parents < 0)[0])

    def matrices(self) -> np.ndarray:
        """(F, J, 3, 3) global rotations."""
        F, J = self.rotations.shape[:2]
        return Rotation.from_quat(self.rotations.reshape(-1, 4)).as_matrix().reshape(F, J, 3, 3)

    def positions(self, matrices: np.ndarray | None = None) -> np.ndarray:
        """(F, J, 3) joint positions by forward kinematics, mm."""
        G = self.matrices() if matrices is None else matrices
        P = np.empty(G.shape[:2] + (3,))
        for j, p in enumerate(self.parents):
            if p < 0:
                P[:, j] = self.root
            else:
                P[:, j] = P[:, p] + np.einsum("fij,j->fi", G[:, p], self.rest[j] - self.rest[p])
        return P

    def resample(self, times: np.ndarray) -> "Animation":
        """The animation at other times: slerp per joint, linear root (clamped at the ends)."""
        times = np.clip(np.asarray(times, float), self.times[0], self.times[-1])
        if self.n_frames == 1:
            return Animation(self.names, self.parents, self.rest,
                             np.repeat(self.rotations, len(times), 0),
                             np.repeat(self.root, len(times), 0), times)
        rot = np.empty((len(times), len(self.names), 4))
        for j in range(len(self.names)):
            rot[:, j] = Slerp(self.times, Rotation.from_quat(self.rotations[:, j]))(times).as_quat()
        root = np.stack([np.interp(times, self.times, self.root[:, c]) for c in range(3)], -1)
        return Animation(self.names, self.parents, self.rest, rot, root, times)

    @staticmethod
    def from_bvh(motion: BvhMotion, *, to_world: np.ndarray = Y_UP_TO_Z_UP,
                 scale: float = 10.0) -> "Animation":
        """From a BVH motion: its zero-rotation pose is the rest pose; `to_world` rotates the
        file's axes into the world's (default y up → z up) and `scale` converts file units to
        mm (CMU files are in centimetre-like units: 10)."""
        P, G = motion.global_transforms()
        C = np.asarray(to_world, float)
        rest = scale * motion.rest_positions() @ C.T
        Gw = C @ G @ C.T
        F, J = G.shape[:2]
        quats = Rotation.from_matrix(Gw.reshape(-1, 3, 3)).as_quat().reshape(F, J, 4)
        root = scale * P[:, int(np.flatnonzero(motion.parents < 0)[0])] @ C.T
        times = np.arange(F) * motion.frame_time
        return Animation(list(motion.names), np.asarray(motion.parents), rest, quats, root, times)


def bone_skeleton(anim: Animation, min_bone_mm: float = 1e-6) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The animation's rest skeleton as a graph for matching.

    Joints that coincide with their parent (zero-length bones, such as CMU's hip joints) are
    merged into one node.

    Returns
    -------
    nodes : (N, 3) float ndarray
        Rest positions, mm.
    edges : (E, 2) int ndarray
        One edge per bone of nonzero length.
    node_of_joint : (J,) int ndarray
        The node each joint sits on.
    carrier : (E,) int ndarray
        For each edge, the joint whose rotation moves it (the bone's parent joint).
    """
    J = len(anim.names)
    node_of = np.empty(J, int)
    nodes: list[np.ndarray] = []
    edges, carrier = [], []
    for j, p in enumerate(anim.parents):
        if p >= 0 and np.linalg.norm(anim.rest[j] - anim.rest[p]) <= min_bone_mm:
            node_of[j] = node_of[p]
            continue
        node_of[j] = len(nodes)
        nodes.append(anim.rest[j])
        if p >= 0:
            edges.append((node_of[p], node_of[j]))
            carrier.append(p)
    return np.array(nodes), np.array(edges, int).reshape(-1, 2), node_of, np.array(carrier, int)
