"""Repeatable Open3D calls in a program that runs them in several threads.

A seeded Open3D call holds Open3D's one random generator (:func:`open3d_seeded`). Open3D
(TBB) parallelises reductions whose partial sums add up in the order threads finish, so the
same call can give a result that differs in the last bits, and tracking over a video grows
that into millimetres: inside :func:`open3d_single_threaded` each call runs on its calling
thread alone, and the cores are still used by objects built in parallel
(``ReconConfig.workers``). Open3D's thread limit is process-wide: the blocks count their
users, so overlapping blocks in two threads keep the limit until the last one ends, and
then the limit from before the first is restored. (torch's thread count is per thread:
:mod:`ovow.recon.deform` sets and restores it on its own thread.)

Not covered: Open3D 0.20's tensor RGB-D odometry with ``Method.Hybrid`` (the camera stage under a
moving camera) gives other poses in other processes even on one thread, and its first call in a
process differs from the later ones (``PointToPlane`` and ``Intensity`` repeat exactly), so a
reconstruction under a moving camera can differ from run to run. (The 1e-8 a still-camera track used to
pick up and grow came from OpenCV's ``DIST_MASK_PRECISE`` distance transform, which is not repeatable:
:mod:`ovow.recon.track` uses SciPy's.)
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

from ovow.errors import require

_OPEN3D_RANDOM = threading.Lock()
_LIMIT = threading.Lock()
_limit_users = 0  # open3d_single_threaded blocks now open, in any thread
_limit_before = 0  # Open3D's thread limit before the first of them


@contextmanager
def open3d_seeded(seed: int, feature: str = "seeded RANSAC") -> Iterator:
    """Open3D with its random generator seeded, held by this thread alone until the block ends.

    Open3D keeps one generator per process: two threads drawing from it (objects meshed in
    parallel, ``ReconConfig.workers``) interleave their draws, and a seeded RANSAC plane then
    depends on timing. Yields the ``open3d`` module; ``feature`` names what needs it, for the
    error raised when it is not installed.
    """
    o3d = require("open3d", feature)
    with _OPEN3D_RANDOM:
        o3d.utility.random.seed(int(seed))
        yield o3d


@contextmanager
def open3d_single_threaded() -> Iterator:
    """Open3D's calls run on their calling thread alone until the block ends (usable as a decorator).

    Its ICP sums the normal equations in TBB's thread order: the same registration gave
    another pose run to run, and a barely observable motion (a bar mostly hidden under a
    slab) grew that into centimetres over a video.
    """
    global _limit_users, _limit_before
    o3d = require("open3d", "reconstruction")
    with _LIMIT:
        if _limit_users == 0:
            _limit_before = o3d.utility.get_max_threads()
            o3d.utility.set_max_threads(1)
        _limit_users += 1
    try:
        yield
    finally:
        with _LIMIT:
            _limit_users -= 1
            if _limit_users == 0:
                o3d.utility.set_max_threads(_limit_before)
