"""Stage 5 (paper section 3.2.3 and 3.3.1, eq. 4-5): metric scale of a mesh from depth.

With metric depth the mesh stage already works in metres (scale 1). The RGB-only path and
neural mesh backends produce canonical-scale meshes; they scale them with:

- :func:`initial_scale`, eq. 4: the ratio of bounding-box diagonals of the back-projected
  masked depth ``Q`` and of the mesh;
- :func:`refine_scale`, eq. 5: ``argmin_s sum_m w_m ||q̄_depth - s q̄_mesh||²`` over centred
  3D correspondences, minimised with L-BFGS-B, with the largest ``trim`` fraction of the
  residuals dropped (re-selected until the kept set stops changing, re-centring each time).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ovow.errors import InputError


@dataclass(frozen=True)
class ScaleConfig:
    """Defaults of the scale stage."""

    trim: float = 0.05  #: fraction of the largest residuals dropped (paper eq. 5: "top 5 %")
    rounds: int = 10  #: most re-selections of the trimmed set
    min_scale: float = 1e-6  #: lower bound of the L-BFGS-B search (the scale is positive)


def initial_scale(points: np.ndarray, mesh_vertices: np.ndarray) -> float:
    """Paper eq. 4: ``||diag(Q)|| / ||diag(M)||`` of axis-aligned bounding boxes.

    Parameters
    ----------
    points : (N, 3) back-projected masked depth of the anchor frame (metres)
    mesh_vertices : (V, 3) vertices of the canonical mesh (any unit)
    """
    q = _points(points, "points")
    m = _points(mesh_vertices, "mesh_vertices")
    dm = float(np.linalg.norm(np.ptp(m, axis=0)))
    if dm <= 0:
        raise InputError("mesh_vertices span no volume (bounding-box diagonal 0); the mesh is degenerate")
    return float(np.linalg.norm(np.ptp(q, axis=0))) / dm


def refine_scale(q_depth: np.ndarray, q_mesh: np.ndarray, weights: np.ndarray | None = None, *,
                 trim: float = ScaleConfig.trim, s0: float = 1.0, config: ScaleConfig = ScaleConfig()) -> float:
    """Paper eq. 5: the scale ``s`` taking the mesh correspondences onto the depth ones.

    Parameters
    ----------
    q_depth : (M, 3) correspondences from the depth (metres)
    q_mesh : (M, 3) the matching mesh points (canonical units)
    weights : (M,) match confidences ``w_m`` >= 0 (default: all 1)
    trim : fraction of the largest residuals left out
    s0 : starting scale (e.g. :func:`initial_scale`)
    config : :class:`ScaleConfig` (rounds, bounds)

    Returns
    -------
    float, the scale multiplying ``q_mesh``
    """
    from scipy.optimize import minimize

    qd = _points(q_depth, "q_depth")
    qm = _points(q_mesh, "q_mesh")
    if qd.shape != qm.shape:
        raise InputError(f"q_depth and q_mesh must match, got {qd.shape} and {qm.shape}")
    w = np.ones(len(qd)) if weights is None else np.asarray(weights, np.float64)
    if w.shape != (len(qd),) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise InputError(f"weights must be ({len(qd)},) finite, >= 0 and not all 0")
    if not 0 <= trim < 1:
        raise InputError(f"trim must be in [0, 1), got {trim}")
    if not np.isfinite(s0) or s0 <= 0:
        raise InputError(f"s0 must be a positive scale, got {s0}")

    n_keep = max(3, int(np.ceil((1.0 - trim) * len(qd))))
    keep = np.arange(len(qd))
    s = float(s0)
    for _ in range(config.rounds):
        wk = w[keep]
        cd = qd[keep] - np.average(qd[keep], axis=0, weights=wk)
        cm = qm[keep] - np.average(qm[keep], axis=0, weights=wk)

        def cost(x, cd=cd, cm=cm, wk=wk):
            r = cd - x[0] * cm
            return float(np.sum(wk * np.einsum("ij,ij->i", r, r))), np.array([-2.0 * np.sum(wk * np.einsum("ij,ij->i", r, cm))])

        s = float(minimize(cost, [s], jac=True, method="L-BFGS-B", bounds=[(config.min_scale, None)]).x[0])
        # residuals of every correspondence under this fit, centred like the kept set
        ctr_d = np.average(qd[keep], axis=0, weights=wk)
        ctr_m = np.average(qm[keep], axis=0, weights=wk)
        res = np.linalg.norm((qd - ctr_d) - s * (qm - ctr_m), axis=1)
        new_keep = np.sort(np.argsort(res, kind="stable")[:n_keep])
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return s


def _points(arr, name: str) -> np.ndarray:
    a = np.asarray(arr, np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) < 2:
        raise InputError(f"{name} must be (N, 3) with N >= 2, got {a.shape}")
    if not np.isfinite(a).all():
        raise InputError(f"{name} has non-finite values (NaN or inf); drop invalid depth first")
    return a
