"""Inverse kinematics for loop poses: a limb end placed inside another body part.

The rotations of a short chain of joints about one rest axis are solved by nonlinear least
squares (`scipy.optimize.least_squares`, trust-region reflective) on the forward kinematics
of `sim.figures.rig_model`, so that the chain's end joint reaches a target point and the joint
before it lies behind the target along an approach direction. Solving after the proportions
are applied keeps the loop closed for every body shape.
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from sim.figures.bodies import EllipsoidSpec, ReachSpec
from sim.figures.errors import FigureError
from sim.figures.rig_model import JointTree

# The solution must put the end within this distance of its target, mm.
REACH_TOLERANCE_MM = 1e-3


def solve_reach(
    tree: JointTree, local: np.ndarray, spec: ReachSpec, ellipsoids: list[EllipsoidSpec]
) -> np.ndarray:
    """Local rotations with the chain of ``spec`` solved.

    Parameters
    ----------
    tree : JointTree
        The (proportion-scaled) joint hierarchy.
    local : ndarray, shape (J, 3, 3)
        Local rotations of the pose; those of ``spec.joints`` are replaced.
    spec : ReachSpec
    ellipsoids : list of EllipsoidSpec
        The body's (scaled) ellipsoids; the one carried by ``spec.anchor`` holds the target.

    Returns
    -------
    ndarray, shape (J, 3, 3)
        The local rotations with the solved chain.
    """
    chain = [tree.index(n) for n in spec.joints]
    end = tree.index(spec.end)
    via = int(tree.parents[end])
    anchor = next(e for e in ellipsoids if e.joint == spec.anchor)
    a = tree.index(spec.anchor)
    joints, rot = tree.forward_kinematics(local)
    centre = joints[a] + rot[a] @ (np.array(anchor.centre) - tree.rest[a])
    target = centre + rot[a] @ (np.array(spec.target) * np.array(anchor.semi_axes))
    approach = rot[a] @ np.array(spec.approach)
    hand = np.linalg.norm(tree.rest[end] - tree.rest[via])
    goal = np.concatenate([target - hand * approach, target])
    axis = np.eye(3)[spec.axis]

    def with_angles(x: np.ndarray) -> np.ndarray:
        out = local.copy()
        out[chain] = Rotation.from_rotvec(np.outer(x, axis)).as_matrix()
        return out

    def residual(x: np.ndarray) -> np.ndarray:
        p, _ = tree.forward_kinematics(with_angles(x))
        return np.concatenate([p[via], p[end]]) - goal

    fit = least_squares(residual, np.array(spec.guess, dtype=float), xtol=1e-12, ftol=1e-12)
    miss = float(np.abs(fit.fun).max())
    if miss > REACH_TOLERANCE_MM:
        raise FigureError(
            f"{spec.end} cannot reach {np.round(target, 1).tolist()} inside {spec.anchor} "
            f"with these proportions (misses by {miss:.1f} mm)"
        )
    return with_angles(fit.x)
