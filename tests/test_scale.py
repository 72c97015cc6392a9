"""Scale stage (paper eq. 4-5): bounding-box initial scale and trimmed, weighted L-BFGS-B refinement."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ovow.errors import InputError
from ovow.recon.scale import initial_scale, refine_scale


def _correspondences(scale: float, n: int = 400, noise: float = 0.0, outliers: float = 0.0, seed: int = 0):
    """Mesh points in canonical units, and the depth points they map to at ``scale`` (rotated, moved)."""
    rng = np.random.default_rng(seed)
    q_mesh = rng.uniform(-1, 1, (n, 3)) * [0.5, 0.3, 0.2]
    q_depth = scale * q_mesh + [0.3, -0.1, 0.9] + rng.normal(0, noise, (n, 3))
    bad = rng.random(n) < outliers
    q_depth[bad] += rng.normal(0, 0.3, (int(bad.sum()), 3))
    return q_depth, q_mesh, bad


@pytest.mark.parametrize("scale", [0.3, 1.0, 1.3, 4.0])
def test_initial_scale_is_the_diagonal_ratio(scale):
    q_depth, q_mesh, _ = _correspondences(scale)
    assert initial_scale(q_depth, q_mesh) == pytest.approx(scale, rel=1e-9)


@pytest.mark.parametrize("scale", [0.5, 1.3, 2.5])
def test_refine_recovers_scale_under_noise_and_outliers(scale):
    q_depth, q_mesh, _ = _correspondences(scale, noise=0.002, outliers=0.04, seed=1)
    s0 = initial_scale(q_depth, q_mesh)  # inflated by the outliers
    s = refine_scale(q_depth, q_mesh, s0=s0)
    assert abs(s - scale) / scale < 0.01, (s, s0)
    # without trimming the outliers pull it off
    untrimmed = refine_scale(q_depth, q_mesh, trim=0.0, s0=s0)
    assert abs(untrimmed - scale) > 2 * abs(s - scale)


def test_weights_silence_bad_matches():
    q_depth, q_mesh, bad = _correspondences(1.3, noise=0.001, outliers=0.25, seed=2)
    w = np.where(bad, 1e-6, 1.0)  # a matcher gives its wrong matches low confidence
    assert refine_scale(q_depth, q_mesh, w, trim=0.0) == pytest.approx(1.3, rel=0.005)
    assert abs(refine_scale(q_depth, q_mesh, trim=0.0) - 1.3) > 0.02


@settings(max_examples=25, deadline=None)
@given(st.floats(0.05, 20.0), st.integers(0, 10**6))
def test_exact_correspondences_give_the_scale(scale, seed):
    q_depth, q_mesh, _ = _correspondences(scale, n=50, seed=seed)
    assert refine_scale(q_depth, q_mesh, s0=1.0) == pytest.approx(scale, rel=1e-5)


def test_bad_inputs():
    q_depth, q_mesh, _ = _correspondences(1.0, n=10)
    with pytest.raises(InputError, match="must match"):
        refine_scale(q_depth, q_mesh[:5])
    with pytest.raises(InputError, match="non-finite"):
        refine_scale(np.full((10, 3), np.nan), q_mesh)
    with pytest.raises(InputError, match="weights"):
        refine_scale(q_depth, q_mesh, np.zeros(10))
    with pytest.raises(InputError, match="trim"):
        refine_scale(q_depth, q_mesh, trim=1.0)
    with pytest.raises(InputError, match="degenerate"):
        initial_scale(q_depth, np.zeros((4, 3)))
