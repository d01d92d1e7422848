"""Iterative Laplacian contraction of a point cloud (Au et al. 2008, Cao et al. 2010).

Each iteration t solves, in the least-squares sense,

    [ W_L L_t ]          [    0    ]
    [  W_H,t  ]  P' =    [ W_H,t P_t ]

i.e. the normal equations (W_L² L_tᵀ L_t + W_H,t²) P' = W_H,t² P_t, factorised once per
iteration (sparse LDLᵀ by QDLDL when installed, whose symbolic factorisation is reused since
the pattern never changes; SuperLU otherwise) and solved for the three coordinates. The contraction weight grows
geometrically, W_L ← s_L W_L, and each point's attraction weight follows the shrinking of
its one-ring, W_H,i = W_H0 √(A_i,0 / A_i,t), so points that have already collapsed are held
in place (Au et al., section 4.1). L_t is the cotangent Laplacian at the current positions
with the input's connectivity. The process stops when the total one-ring area has shrunk
below `area_ratio_stop` of its start, or, once below `collapsed_ratio`, when an iteration
shrinks it by less than `slowdown` (the cross-sections are gone), or after `max_iter`; an
iteration that shrinks it by less than `stall`, or that carries the cloud's centroid
farther than `max_drift`, is discarded (`ContractionParams`).

Scale: the cotangent Laplacian is dimensionless, so W_L / W_H balances two lengths and the
result does not depend on the unit. It is not area-normalised, though: on a tube of radius r
sampled at spacing h the eigenvalue of the cross-section mode is ~ (h / r)², so a given
contraction per step needs W_L ~ (r / h)². The starting weight is therefore
W_L0 = c · diag² / Ā (diag the bounding-box diagonal, Ā the mean one-ring area), the same
contraction schedule at any density and unit (Au et al.'s W_L0 = 10⁻³ √A plays that role for
their area-normalised operator).

An iteration that makes the total one-ring area grow again (the system has become stiff
enough to fold the thin rings over), or that shrinks the whole cloud (once the rings are
slivers along the curves, their large cotangents start to shorten the curves themselves), is
discarded and ends the contraction. Cotangents are bounded to [10⁻⁶, 10]
(`laplacian.COT_FLOOR`, `COT_BOUND`) for the same reasons.

References
----------
Au et al., "Skeleton extraction by mesh contraction", SIGGRAPH 2008, section 4.
Cao et al., "Point cloud skeletons via Laplacian-based contraction", SMI 2010, section 3.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

try:  # QDLDL (OSQP's sparse LDLᵀ with AMD ordering) factorises these systems ~6× faster
    import qdldl  # than SuperLU and refactorises a fixed pattern without re-ordering.
except ImportError:  # pragma: no cover - exercised only where qdldl is not installed
    qdldl = None

from skeleton.errors import ContractionError
from skeleton.laplacian import cotangent_laplacian, one_ring_areas


@dataclass(frozen=True)
class ContractionParams:
    """Parameters of `contract`.

    Attributes
    ----------
    wl0_scale : float
        c in W_L0 = c · diag² / Ā (module docstring).
    s_l : float
        Growth factor of W_L per iteration (Au: 2–3).
    wh0 : float
        Starting attraction weight.
    wl_max : float
        Upper bound of W_L (Au: 2048), relative to the start.
    max_iter : int
    area_ratio_stop : float
        Stop when Σ A_t / Σ A_0 falls below this.
    max_growth : float
        An iteration that multiplies Σ A_t by more than this is discarded and ends the
        contraction.
    min_spread : float
        Once Σ A_t / Σ A_0 < collapsed_ratio, an iteration that shrinks the RMS distance of
        the points to their centroid below this fraction of its value before the iteration
        is discarded and ends the contraction: collapsing the last thin cross-sections
        barely changes it (≥ 0.98 on tubes, tori and the figures), shortening the curves
        themselves (a ring shrinking, limbs retracting) does.
    max_spread : float
        Once Σ A_t / Σ A_0 < collapsed_ratio, an iteration that grows the RMS distance of
        the points to their centroid beyond this factor is discarded and ends the
        contraction. Collapsing cross-sections moves the points inwards, not outwards;
        growth of the spread means collapsed parts are being pushed along themselves.
        The waving humanoid with noise (seeds 17, 23) had its limbs collapsed after five
        iterations and the torso still open; the sixth grew the spread by 4.6 and 4.9 %
        while the torso was dragged 25 mm up the raised arm and the small head was carried
        to the junction: 4 ends. From helper-42's diagnosis.
        Bench, 20k points, seeds 1-9, 16-18, 22-27, 31-39 without hand on hip's cases
        before 31 (531 cases): topology 510 -> 518 (those heads, s17 s23 s24; wave with
        holes s9 and s24 and the dog with holes s7, which kept a limb that the drag had
        merged), node p95 487 -> 497, junctions 337 -> 339, ends 477 -> 484; no case lost a
        target. The margin is thin: iterations that grow the spread by 3.9 % (the waving
        humanoid with noise, seed 2) and 3.3 % (the dog with holes, seed 3) are kept and
        needed; at 1.03 the dog lost its tail.
    collapsed_ratio, slowdown : float
        Stop once Σ A_t / Σ A_0 < collapsed_ratio and an iteration shrank it by less than a
        factor slowdown: the cross-sections have collapsed and further steps would only
        shorten the curves.
    stall : float
        Once Σ A_t / Σ A_0 < collapsed_ratio, an iteration that shrinks it by less than this
        factor (less than 5 %) is discarded and ends the contraction: it collapses nothing
        and only carries the contracted cloud along: on the crouched humanoid with noise
        (seed 3) the seventh iteration shrinks the area by 1.7 % (0.0589 -> 0.0579) while moving
        the points by a median 5.8 % of the bounding diagonal, 2.8 times the step before,
        all the same way (the mean move is 0.98 of the mean move length: the torso, held by
        small attraction weights, sags 28 mm towards the feet, whose collapsed rings hold
        them); the contracted cloud's centroid is carried 21.7 mm off the input's, 6.2 mm
        when the iteration is discarded. Bench, 20k points (cases meeting topology / node
        p95 / junctions / ends): seeds 1-3 59 / 59 / 40 / 59 -> 62 / 59 / 42 / 59 of 63
        (hand_on_hip clean and missing seed 2 right, the left hip no longer fused into the
        pelvis; wave missing seed 2 keeps its head), held-out 4-6 59 / 54 / 40 / 57 -> 62 /
        57 / 41 / 57 (crouch noise seed 6 p95 1.42 -> 0.68 %, junction 8.58 -> 2.08 %;
        quadruped clean seed 4 p95 1.99 -> 0.50 %); node mean unchanged. Worse: crouch noise
        seed 3 p95 0.82 -> 0.92 %, tpose noise seed 5 end 0.45 -> 1.64 %, quadruped missing
        seed 4 end 2.18 -> 3.88 % (off target before). Discarding every iteration that stops
        on `slowdown` (shrinking the area by 5-20 %) instead lost the quadruped's tail with
        10 % missing (seed 3) and fused hand_on_hip missing seed 3's left hip into the pelvis.
        Since `max_drift` is 2.5 % (c088339) it discards the crouch's seventh iteration as
        well; where the stall alone decides (session 9, clean and noisy clouds of seeds 3-8:
        21 of 84 stall, 2 change topology without it) is hand on hip with 0.3 % noise, seed
        5 (fifth iteration 4.5 % down, drift 0.51 %; kept, a fourth branch node), the test's
        cloud.
    max_drift : float
        Once Σ A_t / Σ A_0 < collapsed_ratio, an iteration that moves the cloud's centroid
        by more than this fraction of the bounding-box diagonal is discarded and ends the
        contraction. Contraction moves the points to their own local centre, opposite sides
        of a limb in opposite directions, and the centroid barely moves (< 1 % per
        iteration until the last ones, on every bench figure); an iteration that carries
        it several percent slides parts that are already curves along themselves: the
        crouched humanoid at 0.5 mm noise (bench_joints, seed 3) moved 4.7 % in its
        seventh iteration while its torso sagged from 10 to 30 mm below where it was and
        the legs bunched up into one branch (4 ends), so that pose was not the union's
        reference and its set of poses found 7 of the nine joints with 2 false ones (9 and
        1 with the iteration discarded; bench_joints over seeds 0-7: found 0.944 -> 0.972,
        false 0.375 -> 0.25 per seed, seed sets meeting the target 5 -> 6 of 8). Bench, 20k
        points: seeds 1-3 node p95 59 -> 60 of 63 (the dog with noise, seeds 1 and 3: its
        hips 2.61 -> 2.01 and 2.32 -> 1.9 %), nothing worse; seeds 4-6 node mean 61 -> 63,
        topology 63 -> 62: wave with holes, seed 6, lost its head (its sixth iteration,
        3.4 %, discarded: the raised arm, which a hole cut off, was then joined to the
        head's tip); seeds 7-9, never measured before, topology 53 -> 54, p95 57 -> 58,
        ends 54 -> 55, nothing worse. 2 % lost that head as well (a 2.0 % iteration).
        Lowered from 3 % to 2.5 % with max_spread: the waving humanoid with noise, seed 24,
        drifted 1-2.9 % per iteration in iterations 6-9 and lost its head the same way.
    """

    wl0_scale: float = 5.0e-4
    s_l: float = 3.0
    wh0: float = 1.0
    wl_max: float = 2048.0
    max_iter: int = 12
    area_ratio_stop: float = 1.0e-2
    max_growth: float = 1.0
    min_spread: float = 0.95
    collapsed_ratio: float = 0.5
    slowdown: float = 0.8
    stall: float = 0.95
    max_drift: float = 0.025
    max_spread: float = 1.04


@dataclass
class ContractionResult:
    """Contracted positions and how the contraction went.

    Attributes
    ----------
    positions : (n, 3) float64, mm
    iterations : int
    area_ratios : list of float
        Σ A_t / Σ A_0 after each iteration (the last one may be of a discarded iteration).
    spread_ratios : list of float
        RMS distance to the centroid after each iteration over its value before it.
    stop_reason : str
    drifts : list of float
        How far each iteration moved the cloud's centroid, over the bounding-box diagonal.
    """

    positions: np.ndarray
    iterations: int
    area_ratios: list[float] = field(default_factory=list)
    spread_ratios: list[float] = field(default_factory=list)
    stop_reason: str = ""
    drifts: list[float] = field(default_factory=list)


def contract(points: np.ndarray, triangles: np.ndarray,
             params: ContractionParams = ContractionParams()) -> ContractionResult:
    """Contract a point cloud towards its curve skeleton.

    Parameters
    ----------
    points : (n, 3) float64, mm
    triangles : (T, 3) int64
        One-ring triangles (centre, a, b) from `neighbourhood.local_delaunay_one_rings`.
    params : ContractionParams

    Returns
    -------
    ContractionResult
    """
    P = np.asarray(points, np.float64).copy()
    n = len(P)
    a0 = one_ring_areas(P, triangles)
    total0 = a0.sum()
    if not total0 > 0:
        raise ContractionError("contraction: the one-rings have zero total area (flat or degenerate cloud)")
    # Isolated rings (no triangle) get the mean area, so they are neither frozen nor free.
    a0 = np.where(a0 > 0, a0, a0[a0 > 0].mean())
    diag = float(np.linalg.norm(P.max(0) - P.min(0)))
    wl = params.wl0_scale * diag * diag / a0.mean()
    wl_cap = wl * params.wl_max
    wh = np.full(n, params.wh0)
    ratios: list[float] = []
    spreads: list[float] = []
    drifts: list[float] = []
    reason = "max_iter"
    it = 0
    prev = 1.0
    solver = _NormalEquationsSolver()
    prev_spread = _rms_spread(P)
    for it in range(1, params.max_iter + 1):
        L = cotangent_laplacian(P, triangles)
        M = ((wl * wl) * (L.T @ L) + sp.diags(wh * wh)).tocsc()
        M.sort_indices()
        try:
            Pn = solver.solve(M, (wh * wh)[:, None] * P)
        except (RuntimeError, ValueError) as exc:  # singular factor
            raise ContractionError(f"contraction: iteration {it}: {exc}") from exc
        if not np.isfinite(Pn).all():
            raise ContractionError(f"contraction: iteration {it}: non-finite positions")
        at = one_ring_areas(Pn, triangles)
        ratio = float(at.sum() / total0)
        ratios.append(ratio)
        if ratio > params.max_growth * prev:
            reason = "area_grew"
            it -= 1
            break
        spread = _rms_spread(Pn)
        spreads.append(spread / prev_spread)
        drift = float(np.linalg.norm(Pn.mean(0) - P.mean(0))) / diag
        drifts.append(drift)
        if ratio < params.collapsed_ratio and spread < params.min_spread * prev_spread:
            reason = "shrank_lengthwise"
            it -= 1
            break
        if ratio < params.collapsed_ratio and spread > params.max_spread * prev_spread:
            reason = "spread_grew"
            it -= 1
            break
        if ratio < params.collapsed_ratio and ratio > params.stall * prev:
            reason = "stalled"
            it -= 1
            break
        if ratio < params.collapsed_ratio and drift > params.max_drift:
            reason = "drifted"
            it -= 1
            break
        prev_spread = spread
        P = Pn
        if ratio < params.area_ratio_stop:
            reason = "area_ratio"
            break
        if ratio < params.collapsed_ratio and ratio > params.slowdown * prev:
            # the cross-sections are gone; further steps only shrink the curves lengthwise
            reason = "collapsed"
            break
        prev = ratio
        wl = min(wl * params.s_l, wl_cap)
        wh = params.wh0 * np.sqrt(a0 / np.maximum(at, 1e-12 * a0))
    return ContractionResult(positions=P, iterations=it, area_ratios=ratios, spread_ratios=spreads,
                             stop_reason=reason, drifts=drifts)


def _rms_spread(P: np.ndarray) -> float:
    return float(np.sqrt(((P - P.mean(0)) ** 2).sum(1).mean()))


class _NormalEquationsSolver:
    """Sparse SPD solves of successive matrices that share one sparsity pattern.

    The connectivity never changes during contraction, so the symbolic factorisation
    (ordering, elimination tree) is done once and only refreshed if the pattern changed
    (an entry that cancelled to exactly zero).
    """

    def __init__(self) -> None:
        self._solver = None
        self._pattern: tuple[np.ndarray, np.ndarray] | None = None

    def solve(self, M: sp.csc_matrix, rhs: np.ndarray) -> np.ndarray:
        """Solve M X = rhs; M (n, n) csc SPD, rhs (n, 3)."""
        if qdldl is None:
            lu = spla.splu(M, permc_spec="COLAMD")
            return lu.solve(rhs)
        same = (self._pattern is not None and self._pattern[0].shape == M.indices.shape
                and np.array_equal(self._pattern[0], M.indices)
                and np.array_equal(self._pattern[1], M.indptr))
        if same:
            self._solver.update(M)
        else:
            self._solver = qdldl.Solver(M)
            self._pattern = (M.indices.copy(), M.indptr.copy())
        return np.column_stack([self._solver.solve(np.ascontiguousarray(rhs[:, j]))
                                for j in range(rhs.shape[1])])
