"""Resolve interpenetration between reconstructed objects (before assembly).

Each object's unseen volume is completed on its own (down to its support, by symmetry),
so where objects stand close or are stacked, two completions can claim the same space,
and a simulator then pushes them apart violently. The shared volume ``I = A & B``
(manifold3d booleans, so the results stay watertight) is given back in one of two ways:

- **stacked**: the top of the lower object was seen, while the upper object's part in
  ``I`` is the fill below what the camera saw; the object with the **higher top** becomes
  ``it - lower`` and ends on the surface of the one below. A pair is stacked when the
  object with the higher top was filled down to a plane above the other's bottom (the
  reconstruction found it standing on an object), or when ``I`` is thinnest along the
  gravity axis and covers most of that object's footprint (an upper object filled down
  to the floor through the one it stands on). Tops, not bottoms, decide which is upper:
  such an upper object has the same bottom as the one it stands on.
- **under a seen surface** (side by side, when the objects' seen surfaces are given): what the
  camera saw of an object stands on a column of that object (objects rest on their support), so
  when one object's seen surface stands over most of ``I`` and the other's over little of it, the
  first keeps ``I`` and the other becomes ``it - first``: a cone behind a bowl keeps the foot the
  bowl's filled-in back reached into.
- **side by side** (otherwise): each object's face towards the other is hidden from the
  camera (by the other object) and was filled in, so neither completion is more
  trustworthy. ``I`` is split by the upright plane through its centre across its
  thinnest horizontal direction, and each object loses what lies on the other's side
  of it over ``I``'s footprint (its half of ``I``, and any lip of the taller one hanging
  over the shorter one): the two end in contact on that plane.

Static objects are compared at their one pose; a mover is compared with the others at
the first frame, where the exported model starts (a mover's completion that runs into a
neighbour there runs into it at every frame it passes).

A **deformable** keeps its one topology for every frame, so where it shares volume with a
static or rigid object at the first frame, however little, the solid one gives way: it becomes
``it - deformable`` (a block whose hidden top was completed up to the slab lying on it ends on
the slab's underside; the flex would otherwise start 5-8 mm inside it and be thrown off). This
cut runs again after assembly (:func:`cut_by_deformables`), which moves the solids.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ovow.errors import require
from ovow.recon.geometry import horizontal_basis, under_seen
from ovow.scene import Ground, Instance, Mesh, Motion
from ovow.solids import intersection


@dataclass(frozen=True)
class OverlapConfig:
    """When and how shared volume between two reconstructions is removed."""

    #: shared volume (fraction of the smaller object) below which two objects are left alone
    min_shared: float = 0.01
    #: the same for a solid and a deformable: none. A flex started 2 mm inside its neighbours over a
    #: face (0.1-1 cm^3, a fraction of a percent) pushes them as it springs out: a pusher beside a
    #: sponge rocked 6-9 deg in verify, 3.4 deg once cut
    deformable_min_shared: float = 0.0
    #: an object whose bottom is this far (m) above the other's was filled down to an object below it
    raised: float = 0.01
    #: ``I`` thinnest within this angle (deg) of the gravity axis ...
    stacked_angle_deg: float = 45.0
    #: ... and covering this fraction of the upper object's footprint is a stack filled through
    stacked_cover: float = 0.8
    #: directions searched for the thinnest extent of ``I``
    n_directions: int = 256
    #: side by side, an object whose seen surface stands over at least this share of ``I`` (straight above
    #: it, :func:`~ovow.recon.geometry.under_seen`) ...
    owned_share: float = 0.5
    #: ... while the other's stands over at most this share keeps all of ``I``: suite 4d seed 5 (no masks), a cone
    #: behind a bowl stands over 70 % of the 36 cm^3 they share, the bowl over 9 % (95 % of it is the true cone's)
    owned_other_max: float = 0.2
    #: column width (m) of the seen-surface test, and the spacing floor of the samples of ``I``
    owned_cell: float = 0.003
    #: samples of ``I``'s bounding box at most
    owned_samples: int = 30_000


def _world(inst: Instance) -> np.ndarray:
    return inst.world_vertices(0)


def _colours(old: Instance, new_world: np.ndarray) -> np.ndarray | None:
    """Vertex colours for the cut mesh: each new vertex takes its nearest old vertex's colour."""
    if old.mesh.vertex_colors is None:
        return None
    from scipy.spatial import cKDTree

    _, idx = cKDTree(_world(old)).query(new_world)
    return old.mesh.vertex_colors[idx]


def _shared(a: Instance, b: Instance, wa: np.ndarray, wb: np.ndarray, min_shared: float):
    """(manifold a, manifold b, shared manifold, shared volume m^3) of two instances with world vertices
    ``wa`` / ``wb``, or None when they share no more than ``min_shared`` of the smaller one."""
    if (wa.max(0) < wb.min(0)).any() or (wb.max(0) < wa.min(0)).any():
        return None  # boxes apart: nothing shared
    ma, mb, shared = intersection(wa, a.mesh.faces, wb, b.mesh.faces, "overlap removal")
    volume = shared.volume()
    if volume <= min_shared * min(ma.volume(), mb.volume()):
        return None
    return ma, mb, shared, volume


def _instance_from(inst: Instance, manifold) -> Instance | None:
    """``inst`` with the (world frame, frame 0) largest part of ``manifold`` as its mesh, or None when unusable."""
    parts = manifold.decompose()
    if not parts:
        return None
    mesh = max(parts, key=lambda m: m.volume()).to_mesh()
    world = np.asarray(mesh.vert_properties, np.float64)[:, :3]
    faces = np.asarray(mesh.tri_verts, np.int64)
    pose = inst.poses[0]
    local = (world - pose[:3, 3]) @ pose[:3, :3]
    try:
        cut = Mesh(local, faces, vertex_colors=_colours(inst, world))
    except ValueError:
        return None
    if not cut.watertight or cut.volume <= 0:
        return None
    return dataclasses.replace(inst, mesh=cut)


def sphere_directions(n: int) -> np.ndarray:
    """(n, 3) unit directions spread over a half-sphere (Fibonacci); a direction and its opposite
    give the same extent, so half is enough."""
    k = np.arange(n) + 0.5
    z = k / n
    phi = np.pi * (1 + 5**0.5) * k
    r = np.sqrt(1 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def horizontal_directions(n: int, up: np.ndarray) -> np.ndarray:
    """(n, 3) unit directions across ``up`` over half a turn."""
    e1, e2 = horizontal_basis(up)
    a = np.pi * (np.arange(n) + 0.5) / n
    return np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2


def thinnest_direction(points: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """The row of ``directions`` (K, 3) along which ``points`` (N, 3) have the smallest extent."""
    proj = points @ directions.T
    return directions[int(np.argmin(proj.max(axis=0) - proj.min(axis=0)))]


def _footprint(points: np.ndarray, up: np.ndarray) -> float:
    """Area (m^2) of the convex hull of ``points`` (N, 3) seen along ``up``."""
    from scipy.spatial import ConvexHull, QhullError

    flat = horizontal_directions(2, up)
    try:
        return float(ConvexHull(points @ np.stack([flat[0], np.cross(up, flat[0])], axis=1)).volume)
    except QhullError:  # flat in plan
        return 0.0


def _stacked(wi: np.ndarray, wj: np.ndarray, shared_points: np.ndarray, up: np.ndarray, config: OverlapConfig) -> bool:
    """Whether the object with the higher top (world vertices ``wi`` or ``wj``) stands on the other."""
    hi, hj = wi @ up, wj @ up
    upper, other = (hi, hj) if hi.max() > hj.max() else (hj, hi)
    if upper.min() > other.min() + config.raised:
        return True
    direction = thinnest_direction(shared_points, sphere_directions(config.n_directions))
    if abs(direction @ up) < np.cos(np.radians(config.stacked_angle_deg)):
        return False
    w_upper = wi if hi.max() > hj.max() else wj
    return _footprint(shared_points, up) >= config.stacked_cover * _footprint(w_upper, up)


def _shared_under_seen(shared, seen: tuple[np.ndarray | None, np.ndarray | None], up: np.ndarray, config: OverlapConfig
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """Samples (S, 3) inside the shared volume (a manifold) and (2, S) bool: which lie straight below each
    object's seen surface (world points at the first frame); None when either was not given."""
    if any(s is None or len(s) == 0 for s in seen):
        return None
    import trimesh

    mesh = shared.to_mesh()
    tm = trimesh.Trimesh(np.asarray(mesh.vert_properties, np.float64)[:, :3], np.asarray(mesh.tri_verts), process=False)
    lo, hi = tm.bounds
    step = max(config.owned_cell / 2, float(np.prod(hi - lo) / config.owned_samples) ** (1 / 3))
    axes = [np.arange(a + step / 2, b, step) for a, b in zip(lo, hi)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = grid[tm.contains(grid)] if len(grid) else grid
    if len(inside) == 0:
        return None
    return inside, np.stack([under_seen(inside, s, up, config.owned_cell) for s in seen])


def _owner(shares: tuple[float, float], config: OverlapConfig) -> int | None:
    """0 or 1: the object whose seen surface stands over the shared volume (``shares``), or None."""
    for k in (0, 1):
        if shares[k] >= config.owned_share and shares[1 - k] <= config.owned_other_max:
            return k
    return None


def _upright_prism(manifold3d, points: np.ndarray, a: Instance, b: Instance, up: np.ndarray):
    """The convex hull of ``points`` (N, 3, world) swept along gravity past both objects, up and down."""
    reach = float(np.ptp(np.concatenate([_world(a), _world(b)]) @ up)) + 1.0
    return manifold3d.Manifold.hull_points(np.concatenate([points + reach * up, points - reach * up]).tolist())


def _split(manifold3d, a: Instance, b: Instance, ma, mb, points: np.ndarray, direction: np.ndarray, up: np.ndarray):
    """Both objects cut by the upright plane across ``direction`` through the centre of the shared volume.

    ``points`` (N, 3) are the shared volume's vertices (world). Each loses what lies on the
    other's side of the plane within the upright prism over them: its half of the shared volume, and any part of the taller one's completion
    that hangs over the shorter one beyond the plane (a lip that would rest on it).
    """
    centre = points.mean(axis=0)
    if direction @ (_world(b).mean(axis=0) - _world(a).mean(axis=0)) < 0:
        direction = -direction  # from a towards b
    offset = float(direction @ centre)
    b_side, a_side = _upright_prism(manifold3d, points, a, b, up).split_by_plane(direction.tolist(), offset)
    return _instance_from(a, ma - b_side), _instance_from(b, mb - a_side)


def resolve_overlaps(
    instances: list[Instance], support: Ground | None, config: OverlapConfig | None = None, *,
    seen: dict[str, np.ndarray] | None = None,
) -> tuple[list[Instance], list[str]]:
    """Rigid and static instances with shared volume at the first frame, made to touch instead.

    ``seen`` maps labels to (N, 3) world points of each object's seen surface at the first frame; side by
    side, shared volume mostly under one object's seen surface goes to it. Returns the new instance list
    (same order) and a note per change made or refused.
    Deformables keep their mesh; a solid object sharing volume with one at the first frame is cut by it.
    """
    seen = seen or {}
    config = config or OverlapConfig()
    manifold3d = require("manifold3d", "overlap removal")
    up = np.array([0.0, 0.0, 1.0]) if support is None else support.normal
    out = list(instances)
    notes: list[str] = []
    solid = [i for i, inst in enumerate(out) if inst.motion != Motion.DEFORMABLE]
    for ai, i in enumerate(solid):
        for j in solid[ai + 1 :]:
            wi, wj = _world(out[i]), _world(out[j])
            found = _shared(out[i], out[j], wi, wj, config.min_shared)
            if found is None:
                continue
            mi, mj, shared, volume = found
            label_i, label_j = out[i].label, out[j].label
            points = np.asarray(shared.to_mesh().vert_properties, np.float64)[:, :3]
            if _stacked(wi, wj, points, up, config):
                upper, lower = (i, j) if (wi @ up).max() > (wj @ up).max() else (j, i)
                cut = _instance_from(out[upper], (mi if upper == i else mj) - (mj if upper == i else mi))
                if cut is None:
                    notes.append(f"{label_i} and {label_j} share {volume * 1e6:.0f} cm^3; the cut failed, left as is")
                    continue
                out[upper] = cut
                notes.append(f"{out[upper].label} cut by {out[lower].label} ({volume * 1e6:.0f} cm^3 shared, stacked)")
                continue
            over = _shared_under_seen(shared, (seen.get(label_i), seen.get(label_j)), up, config)
            shares = None if over is None else tuple(float(x.mean()) for x in over[1])
            owner = None if shares is None else _owner(shares, config)
            if owner is not None:
                keep, lose = (i, j) if owner == 0 else (j, i)
                m_keep, m_lose = (mi, mj) if keep == i else (mj, mi)
                # ... and what of the other hangs over it, where the other's own seen surface does not stand
                # (the bowl's filled-in back over the cone's foot: the cone would be stacked on it)
                free = over[0][~over[1][1 - owner]]
                if len(free) >= 4:
                    m_lose = m_lose - _upright_prism(manifold3d, free, out[i], out[j], up)
                cut = _instance_from(out[lose], m_lose - m_keep)
                if cut is not None:
                    out[lose] = cut
                    notes.append(f"{out[lose].label} cut by {out[keep].label} ({volume * 1e6:.0f} cm^3 shared, "
                                 f"{100 * shares[owner]:.0f} % under {out[keep].label}'s seen surface, "
                                 f"{100 * shares[1 - owner]:.0f} % under {out[lose].label}'s)")
                    continue
            direction = thinnest_direction(points, horizontal_directions(config.n_directions, up))
            new_i, new_j = _split(manifold3d, out[i], out[j], mi, mj, points, direction, up)
            if new_i is None or new_j is None:
                notes.append(f"{label_i} and {label_j} share {volume * 1e6:.0f} cm^3; the split failed, left as is")
                continue
            out[i], out[j] = new_i, new_j
            under = "" if shares is None else f"; {100 * shares[0]:.0f} / {100 * shares[1]:.0f} % under their seen surfaces"
            notes.append(f"{label_i} and {label_j} split ({volume * 1e6:.0f} cm^3 shared, side by side{under})")
    out, deformable_notes = cut_by_deformables(out, config)
    return out, notes + deformable_notes


def cut_by_deformables(instances: Sequence[Instance], config: OverlapConfig | None = None) -> tuple[list[Instance], list[str]]:
    """Static and rigid instances sharing volume with a deformable at the first frame, cut by it.

    A deformable keeps its one topology, so the solid one gives way (``it - deformable``), however
    little they share (``deformable_min_shared``). Run before assembly (by :func:`resolve_overlaps`)
    and again after it (:func:`ovow.physics.assemble.assemble`), which levels, lifts and drops the
    solids: deformable seed 2's pusher was 0.92 cm^3 inside its sponge in the assembled scene.
    Returns the new list (same order) and a note per change made or refused.
    """
    config = config or OverlapConfig()
    out = list(instances)
    notes: list[str] = []
    solid = [i for i, inst in enumerate(out) if inst.motion != Motion.DEFORMABLE]
    for d in (k for k, inst in enumerate(out) if inst.motion == Motion.DEFORMABLE):
        for i in solid:
            found = _shared(out[i], out[d], _world(out[i]), _world(out[d]), config.deformable_min_shared)
            if found is None:
                continue
            mi, md, _, volume = found
            cut = _instance_from(out[i], mi - md)
            if cut is None:
                notes.append(f"{out[i].label} and {out[d].label} share {volume * 1e6:.2f} cm^3; the cut failed, left as is")
                continue
            out[i] = cut
            notes.append(f"{out[i].label} cut by {out[d].label} ({volume * 1e6:.2f} cm^3 shared, deformable)")
    return out, notes
