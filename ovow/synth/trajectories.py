"""Kinematic paths of rigid movers: linear, circular and random-walk, kept on the ground.

A mover slides on its support plane: its pose at frame t is its settled pose turned by
``yaw[t]`` about the vertical through its origin and shifted by ``xy[t]``, so its height
and its contact with the ground never change. Paths ease in and out (smoothstep) so
velocities start and end at zero, like an object pushed and let go. A path is kept only
if the mover's hull never overlaps another object's deeper than at the start.

Each path function takes ``(n_frames, fps, rng, scale, away)`` (``scale`` shrinks the
path after failed tries, ``away`` is the heading in radians that leads out of the group)
and returns offsets ``xy`` (T, 2) metres and turns ``yaw`` (T,) radians, both zero at frame 0.
"""

from __future__ import annotations

import numpy as np

from ovow.errors import SimulationError
from ovow.synth.layout import rz
from ovow.synth.sim import HullDistance

#: paths tried per mover; after every 8 failures the path is made shorter
TRIES = 40
#: overlap tolerance on hull distances, metres (settling leaves sub-millimetre contacts)
OVERLAP_TOL = 1e-4


def _ease(n_frames: int) -> np.ndarray:
    u = np.linspace(0.0, 1.0, n_frames) if n_frames > 1 else np.zeros(1)
    return u * u * (3.0 - 2.0 * u)


def linear(n_frames: int, fps: float, rng: np.random.Generator, scale: float, away: float) -> tuple[np.ndarray, np.ndarray]:
    """A straight push of 8-20 cm with a 20-85 degree turn, heading within 60 degrees of ``away`` (rad)."""
    s = _ease(n_frames)
    theta = away + rng.uniform(-np.pi / 3, np.pi / 3)
    length = rng.uniform(0.08, 0.2) * scale
    turn = rng.choice([-1, 1]) * rng.uniform(0.35, 1.5) * scale
    return length * s[:, None] * np.array([np.cos(theta), np.sin(theta)]), turn * s


def circular(n_frames: int, fps: float, rng: np.random.Generator, scale: float, away: float) -> tuple[np.ndarray, np.ndarray]:
    """An arc of 60-170 degrees about a centre 6-15 cm away, on the ``away`` side; the object turns with the arc."""
    s = _ease(n_frames)
    rho, phi = rng.uniform(0.06, 0.15), away + rng.uniform(-np.pi / 2, np.pi / 2)
    sweep = rng.choice([-1, 1]) * rng.uniform(np.radians(60), np.radians(170)) * scale
    centre = rho * np.array([np.cos(phi), np.sin(phi)])
    angle = sweep * s
    start = -centre
    c, sn = np.cos(angle), np.sin(angle)
    xy = centre + np.stack([c * start[0] - sn * start[1], sn * start[0] + c * start[1]], axis=1)
    return xy, angle


def random_walk(n_frames: int, fps: float, rng: np.random.Generator, scale: float, away: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant speed (4-10 cm/s) with a smoothly wandering heading that starts near ``away``; the object turns with it."""
    from scipy.ndimage import gaussian_filter1d

    dt = 1.0 / fps
    speed = rng.uniform(0.04, 0.1) * scale
    turn_rate = gaussian_filter1d(rng.normal(0.0, 6.0, n_frames), sigma=max(n_frames / 12, 1.0))
    heading = away + rng.uniform(-np.pi / 3, np.pi / 3) + np.cumsum(turn_rate) * dt
    step = speed * dt * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    step[0] = 0.0
    return np.cumsum(step, axis=0), heading - heading[0]


PATHS = {"linear": linear, "circular": circular, "random-walk": random_walk}


def apply_path(rest: np.ndarray, xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(T, 4, 4) poses: ``rest`` (4, 4) turned by ``yaw`` (T,) about its vertical, shifted by ``xy`` (T, 2)."""
    out = np.repeat(rest[None], len(yaw), axis=0)
    for t in range(len(yaw)):
        out[t, :3, :3] = rz(yaw[t]) @ rest[:3, :3]
        out[t, :2, 3] = rest[:2, 3] + xy[t]
    return out


def plan_movers(rest: list[np.ndarray], candidates: list[int], kinds: list[str], hulls: HullDistance, *, n_frames: int,
                fps: float, rng: np.random.Generator, centre: np.ndarray, radius: float) -> dict[int, np.ndarray]:
    """Collision-free paths for ``len(kinds)`` movers picked from ``candidates`` (indices into ``rest``).

    Candidates are tried in order (a mover boxed in by its neighbours is skipped), and
    paths head away from ``centre`` so that movers leave a cluster rather than push into it.

    Parameters
    ----------
    rest : list of (4, 4) settled poses, object-to-world
    candidates : object indices that may move, in order of preference
    kinds : one trajectory kind per mover ("linear", "circular", "random-walk")
    hulls : hull distances of the same objects
    centre : (2,) and radius : the disc (m) movers stay inside, so the camera frames them

    Returns
    -------
    {index: (T, 4, 4) poses}, one entry per kind
    """
    tracks: dict[int, np.ndarray] = {}
    pool = list(candidates)
    for kind in kinds:
        for mover in list(pool):
            poses = _plan_one(mover, kind, rest, tracks, hulls, n_frames, fps, rng, centre, radius)
            if poses is not None:
                tracks[mover] = poses
                pool.remove(mover)
                break
        else:
            raise SimulationError(
                f"no collision-free {kind} path found for any mover after {TRIES} tries each; "
                "try another seed, fewer objects or the 'spread' layout"
            )
    return tracks


def _plan_one(mover, kind, rest, tracks, hulls, n_frames, fps, rng, centre, radius) -> np.ndarray | None:
    others = [j for j in range(len(rest)) if j != mover]
    offset = rest[mover][:2, 3] - centre
    away = float(np.arctan2(offset[1], offset[0])) if np.hypot(*offset) > 1e-6 else float(rng.uniform(0, 2 * np.pi))
    for attempt in range(TRIES):
        scale = 0.8 ** (attempt // 8)
        xy, yaw = PATHS[kind](n_frames, fps, rng, scale, away)
        poses = apply_path(rest[mover], xy, yaw)
        if np.hypot(*(poses[:, :2, 3] - centre).T).max() > radius:
            continue
        if _free(mover, poses, others, rest, tracks, hulls):
            return poses
    return None


def _free(mover, poses, others, rest, tracks, hulls: HullDistance) -> bool:
    start = None
    for t in range(len(poses)):
        frame = {j: (tracks[j][t] if j in tracks else rest[j]) for j in others}
        frame[mover] = poses[t]
        hulls.set_poses(frame)
        dist = np.array([hulls.distance(mover, j) for j in others])
        if start is None:
            start = np.minimum(dist, 0.0)
        if (dist < start - OVERLAP_TOL).any():
            return False
    return True
