"""Where objects start: spread apart, side by side, stacked or cluttered, before gravity settles them.

All objects start upright in their rest orientation, turned by a random yaw, a couple of
millimetres above their support (the ground, or the flat top of a ``flat_top`` asset),
so settling is a short drop. Gaps are measured between convex hulls
(:class:`ovow.synth.sim.HullDistance`), which is what MuJoCo collides; a gap between
hulls is a lower bound on the gap between the meshes.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ovow.errors import InputError, SimulationError
from ovow.scene import make_pose
from ovow.synth.assets import Asset
from ovow.synth.sim import HullDistance

#: start height above the support, metres: the drop that settling absorbs
LIFT = 0.002
#: attempts before a placement step gives up and widens the search
TRIES = 60


@dataclass
class Layout:
    """Start poses of a composed scene.

    ``poses[i]`` (4, 4) is the start pose of ``assets[i]``; ``support`` maps the index of
    an object resting on another to the index of its support.
    """

    assets: list[Asset]
    poses: list[np.ndarray]
    support: dict[int, int] = field(default_factory=dict)


def rz(yaw: float) -> np.ndarray:
    """(3, 3) rotation about +Z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def footprint(asset: Asset) -> float:
    """Radius (m) of the smallest origin-centred circle holding the object's ground footprint."""
    return float(np.linalg.norm(np.asarray(asset.mesh.vertices)[:, :2], axis=1).max())


def half_height(asset: Asset) -> float:
    return float(-np.asarray(asset.mesh.vertices)[:, 2].min())


def rest_pose(asset: Asset, xy, yaw: float, base_z: float = 0.0) -> np.ndarray:
    """(4, 4) pose standing upright on a support at height ``base_z``, ``LIFT`` above it."""
    return make_pose(rz(yaw), [xy[0], xy[1], base_z + half_height(asset) + LIFT])


def _stack_pair(assets: list[Asset]) -> tuple[int, int] | None:
    """(top, base): the flat-topped object with the largest top and the smallest other object."""
    bases = [i for i, a in enumerate(assets) if a.flat_top]
    if not bases or len(assets) < 2:
        return None
    base = max(bases, key=lambda i: float(np.ptp(assets[i].mesh.vertices[:, :2], axis=0).min()))
    top = min((i for i in range(len(assets)) if i != base), key=lambda i: footprint(assets[i]))
    return top, base


def _fit_on(top: Asset, base: Asset) -> Asset:
    """``top`` scaled down, if needed, so its footprint fits inside the base's top face."""
    room = 0.45 * float(np.ptp(base.mesh.vertices[:, :2], axis=0).min())
    r = footprint(top)
    if r <= room:
        return top
    mesh = top.mesh.copy()
    mesh.apply_scale(room / r)
    return replace(top, mesh=mesh)


def place(assets: list[Asset], layout: str, rng: np.random.Generator, *, touch_gap=(0.0, 0.005), margin: float = 0.03,
          reserved: tuple[float, float, float] | None = None) -> Layout:
    """Start poses for ``assets`` in ``layout`` (spread | touching | stacked | clutter).

    ``reserved`` is a disc ``(x, y, radius)`` on the ground kept free (the deformable set-up).
    """
    assets = list(assets)
    support: dict[int, int] = {}
    want_stack = layout == "stacked" or (layout == "clutter" and rng.random() < 0.5)
    pair = _stack_pair(assets) if want_stack else None
    if layout == "stacked" and pair is None:
        raise InputError(
            "a stacked layout needs at least two objects, one of them flat-topped (a box, book or can from the "
            "built-in library; user meshes are never used as supports); use more objects or another layout"
        )
    if pair is not None:
        top, base = pair
        assets[top] = _fit_on(assets[top], assets[base])
        support[top] = base
    hulls = HullDistance([a.mesh for a in assets])
    poses: dict[int, np.ndarray] = {}
    ground = [i for i in range(len(assets)) if i not in support]
    if layout in ("touching", "clutter"):
        gap = touch_gap if layout == "touching" else (touch_gap[0], 3 * touch_gap[1])
        _chain(assets, ground, poses, hulls, rng, gap, chained=layout == "touching", reserved=reserved)
    else:
        _spread(assets, ground, poses, rng, margin, reserved)
    for top, base in support.items():
        _stack(assets, top, base, poses, hulls, rng)
    return Layout(assets, [poses[i] for i in range(len(assets))], support)


def _spread(assets, order, poses, rng, margin, reserved) -> None:
    """Rejection sampling in a disc that grows until every footprint fits with ``margin`` clearance."""
    discs = [] if reserved is None else [reserved]
    radius = 1.3 * np.sqrt(sum((footprint(assets[i]) + margin) ** 2 for i in order))
    if reserved is not None:
        radius += reserved[2] + margin
    for k, i in enumerate(order):
        r = footprint(assets[i])
        for attempt in range(10 * TRIES):
            if attempt and attempt % TRIES == 0:
                radius *= 1.2
            rho, phi = radius * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
            xy = np.array([rho * np.cos(phi), rho * np.sin(phi)])
            if k == 1 and attempt < TRIES:
                # the second object just beyond the first: a pair the camera can look across (partial occlusion)
                first = discs[-1]
                xy = np.asarray(first[:2]) + (first[2] + r + margin * rng.uniform(1.0, 1.5)) * np.array([np.cos(phi), np.sin(phi)])
            if all(np.hypot(*(xy - d[:2])) >= r + d[2] + margin for d in discs):
                break
        else:  # pragma: no cover - the disc grows without bound, so this needs absurd inputs
            raise SimulationError("could not place the objects apart; use fewer or smaller objects")
        discs.append((xy[0], xy[1], r))
        poses[i] = rest_pose(assets[i], xy, rng.uniform(0, 2 * np.pi))


def _clear(i: int, poses, hulls: HullDistance, skip: int | None = None, tol: float = 0.0) -> bool:
    """True when object i's hull does not overlap any placed object (other than ``skip``)."""
    hulls.set_poses(poses)
    return all(hulls.distance(i, j) >= tol for j in poses if j not in (i, skip))


def _chain(assets, order, poses, hulls, rng, gap, *, chained: bool, reserved) -> None:
    """Each object beside an already placed one, hull gap drawn from ``gap``.

    ``chained`` puts each next to the previous one, heading roughly the same way (a
    row); otherwise next to any placed one in any direction (a cluster).
    """
    first = order[0]
    start = np.zeros(2)
    if reserved is not None:
        phi = rng.uniform(0, 2 * np.pi)
        start = np.asarray(reserved[:2]) + (reserved[2] + footprint(assets[first]) + 0.03) * np.array([np.cos(phi), np.sin(phi)])
    poses[first] = rest_pose(assets[first], start, rng.uniform(0, 2 * np.pi))
    heading = rng.uniform(0, 2 * np.pi)
    for k, i in enumerate(order[1:], 1):
        for attempt in range(TRIES):
            # a row keeps its heading; if that is blocked (by the reserved disc, say) any direction will do
            keep = chained and attempt < TRIES // 2
            anchor = order[k - 1] if chained else order[int(rng.integers(0, k))]
            theta = heading + rng.uniform(-0.5, 0.5) if keep else rng.uniform(0, 2 * np.pi)
            yaw, g = rng.uniform(0, 2 * np.pi), rng.uniform(*gap)
            direction = np.array([np.cos(theta), np.sin(theta)])
            centre = poses[anchor][:2, 3]

            def at(s, i=i, centre=centre, direction=direction, yaw=yaw):
                return rest_pose(assets[i], centre + s * direction, yaw)

            lo, hi = 0.0, footprint(assets[i]) + footprint(assets[anchor]) + g + 0.01
            for _ in range(30):  # bisection on the hull gap, monotone along a ray once apart
                mid = 0.5 * (lo + hi)
                hulls.set_poses({anchor: poses[anchor], i: at(mid)})
                lo, hi = (mid, hi) if hulls.distance(i, anchor) < g else (lo, mid)
            poses[i] = at(hi)
            far_from_reserved = reserved is None or np.hypot(*(poses[i][:2, 3] - reserved[:2])) >= reserved[2] + footprint(assets[i])
            if far_from_reserved and _clear(i, poses, hulls, skip=anchor):
                break
            del poses[i]
        else:
            raise SimulationError(
                f"could not place object {k} beside the others after {TRIES} tries; use fewer objects or layout 'spread'"
            )


def _stack(assets, top, base, poses, hulls, rng) -> None:
    """Put ``top`` on the flat top of ``base`` near its centre, clear of the neighbours."""
    b = poses[base]
    room = 0.45 * float(np.ptp(assets[base].mesh.vertices[:, :2], axis=0).min()) - footprint(assets[top])
    top_z = b[2, 3] + float(np.asarray(assets[base].mesh.vertices)[:, 2].max())
    for _ in range(TRIES):
        offset = rng.uniform(-1, 1, 2) * max(room, 0.0) * 0.5
        xy = b[:2, 3] + b[:2, :2] @ offset
        poses[top] = rest_pose(assets[top], xy, rng.uniform(0, 2 * np.pi), base_z=top_z)
        if _clear(top, poses, hulls, skip=base):
            return
    raise SimulationError("could not stack an object without touching its neighbours; try another seed")
