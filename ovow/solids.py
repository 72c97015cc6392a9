"""Volume two watertight meshes share, with manifold3d booleans.

One helper for the two places that ask it: overlap removal before assembly
(:mod:`ovow.recon.overlap`, which cuts the shared volume away) and hull fitting at export
(:mod:`ovow.export.hullfit`, which leaves a real interpenetration for ``ovow verify`` to
report). It sits outside both packages so the exporter does not import from ``ovow.recon``.
"""

from __future__ import annotations

import numpy as np

from ovow.errors import require


def solid(vertices: np.ndarray, faces: np.ndarray, purpose: str = "mesh booleans"):
    """A ``manifold3d.Manifold`` of a watertight triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float, metres (any frame; both operands of a boolean in the same one)
    faces : (F, 3) int, outward-oriented triangles
    purpose : what needs manifold3d (named in the error when it is missing)
    """
    manifold3d = require("manifold3d", purpose)
    return manifold3d.Manifold(manifold3d.Mesh(np.asarray(vertices, np.float32), np.asarray(faces, np.uint32)))


def hull(points: np.ndarray, purpose: str = "mesh booleans"):
    """The convex hull of ``points`` (N, 3), metres, as a manifold (empty when they span no volume)."""
    manifold3d = require("manifold3d", purpose)
    return manifold3d.Manifold.hull_points(np.asarray(points, np.float64).tolist())


def intersection(va: np.ndarray, fa: np.ndarray, vb: np.ndarray, fb: np.ndarray, purpose: str = "mesh booleans"):
    """``(A, B, A & B)`` as manifolds, for meshes ``(va, fa)`` and ``(vb, fb)`` in one frame (see :func:`solid`)."""
    a, b = solid(va, fa, purpose), solid(vb, fb, purpose)
    return a, b, a ^ b


def shared_fraction(va: np.ndarray, fa: np.ndarray, vb: np.ndarray, fb: np.ndarray, purpose: str = "mesh booleans") -> float:
    """Volume the two meshes share as a fraction of the smaller one's volume (0 when either is empty)."""
    a, b, both = intersection(va, fa, vb, fb, purpose)
    smaller = min(a.volume(), b.volume())
    return float(both.volume() / smaller) if smaller > 0 else 0.0
