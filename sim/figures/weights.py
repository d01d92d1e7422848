"""Ground-truth skin weights: inverse-distance falloff from the body parts of each joint.

A vertex's weight for joint ``j`` is

    w_j = (max(d_j, 0) + s) ** -p,   normalised so that the weights of a vertex sum to 1,

where ``d_j`` is the vertex's signed distance (mm) to the nearest body part carried by ``j``
(the round cones of the bones leaving ``j`` and the ellipsoids attached to it, see
`sim.figures.surface`), ``s = SOFTENING_MM`` and ``p = POWER``. For a round cone, ``d_j`` is
the distance to the bone segment minus the local radius, so thick and thin parts are treated
alike. It is the inverse-distance weighting of Shepard (1968) applied to part distances; it is
deterministic, smooth across joints (a vertex half-way between two parts gets about 1/2, 1/2)
and gives a vertex in the middle of a bone weight ≈ 1 for that bone's joint. End joints carry
no parts and get weight 0.
"""
from __future__ import annotations

import numpy as np

from sim.figures.surface import Part

SOFTENING_MM = 2.0
POWER = 4.0


def skin_weights(vertices: np.ndarray, parts: list[Part], n_joints: int) -> np.ndarray:
    """Dense skin weights of mesh vertices.

    Parameters
    ----------
    vertices : ndarray, shape (V, 3), float64, mm
    parts : body parts, each with the index of its carrying joint
    n_joints : int
        J, the number of joints (columns of the result).

    Returns
    -------
    ndarray, shape (V, J), float32
        Rows sum to 1 (to float32 rounding).
    """
    dist = np.full((len(vertices), n_joints), np.inf)
    for part in parts:
        dist[:, part.joint] = np.minimum(dist[:, part.joint], part.sdf(vertices))
    carried = np.isfinite(dist[0])
    raw = np.zeros_like(dist)
    raw[:, carried] = (np.maximum(dist[:, carried], 0.0) + SOFTENING_MM) ** -POWER
    weights = raw / raw.sum(axis=1, keepdims=True)
    return weights.astype(np.float32)


def top_weights(weights: np.ndarray, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` strongest joints of each vertex, renormalised.

    Parameters
    ----------
    weights : ndarray, shape (V, J)
    k : int
        Joints kept per vertex (4, as in GPU skinning with RGBA index/weight textures).

    Returns
    -------
    indices : ndarray, shape (V, k), int32
        Joint indices, strongest first.
    values : ndarray, shape (V, k), float32
        Their weights, summing to 1 per vertex.
    """
    order = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    values = np.take_along_axis(weights, order, axis=1).astype(np.float64)
    values /= values.sum(axis=1, keepdims=True)
    return order.astype(np.int32), values.astype(np.float32)
