"""A flat foot under an object whose reconstructed bottom cannot hold it up (an extension of stage 4).

An object's underside is seldom seen: mesh completion fills it down to the support it
found, and where the foot of an object was hidden behind a neighbour the fill can stop on
the wrong plane. Contact projection (eq. 12) then lowers the object until its lowest point
(often a stray lump of the fill) touches the ground, and the object rests on that lump
alone, with its centre of mass beside it: a simulator tips it over, although every
observed part of it is where the camera saw it.

A rigid body stands on the ground only when the vertical projection of its centre of mass
lies inside its support polygon (the convex hull of its contact with the ground). Where it
does not, the hidden space under the object is filled by the smallest "foot" that makes it
stand: under each part of the object below the lowest height ``h`` whose cross-section
(in plan) holds the centre of mass, the convex hull of that part and its vertical
projection on the ground, less whatever other object occupies that space. The foot only
adds matter below what was reconstructed, in the shadow of the object (where the camera,
looking down at it, cannot have seen empty space); it is bounded by
:attr:`~ovow.physics.config.AssemblyConfig.foot_max` of the object's height, and an object
that needs a taller one is left as it is (``ovow verify`` reports it).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ovow.scene import Instance, Mesh, Motion, Scene


def _inside(points_xy: np.ndarray, c: np.ndarray, margin: float) -> bool:
    """Whether ``c`` (2,) lies at least ``margin`` (m) inside the convex hull of ``points_xy`` (N, 2)."""
    from scipy.spatial import ConvexHull, QhullError

    if len(points_xy) < 3:
        return False
    try:
        hull = ConvexHull(points_xy)
    except QhullError:  # collinear: no area to stand on
        return False
    return bool((hull.equations[:, :2] @ c + hull.equations[:, 2] <= -margin).all())


def foot_height(world: np.ndarray, com: np.ndarray, band: float, margin: float) -> float:
    """Height (m above its lowest point) the object's foot must reach, 0 when it stands as it is.

    ``world`` (V, 3) are the object's vertices in the aligned world, ``com`` (3,) its centre
    of mass; points within ``band`` of its lowest point are its contact with the ground.
    The result is the smallest vertex height whose cross-section below holds ``com``
    ``margin`` inside it (``inf`` when even the whole object does not).
    """
    z = world[:, 2] - world[:, 2].min()
    c = com[:2]
    if _inside(world[z <= band, :2], c, margin):
        return 0.0
    heights = np.unique(z)
    if not _inside(world[:, :2], c, margin):
        return np.inf
    lo, hi = 0, len(heights) - 1  # the cross-section grows with h: bisect for the first that holds c
    while lo < hi:
        mid = (lo + hi) // 2
        if _inside(world[z <= heights[mid], :2], c, margin):
            hi = mid
        else:
            lo = mid + 1
    return float(heights[lo])


def add_feet(scene: Scene, contact: dict[str, bool], band: float, tilt_deg: float, max_fraction: float) -> tuple[Scene, dict]:
    """Static and rigid objects on the ground at frame 0 given a foot where they would tip over.

    Parameters
    ----------
    scene : assembled scene (ground z = 0, +Z up)
    contact : ``{label: True}`` for the objects whose support at frame 0 is the ground, in contact
    band : contact band (m): points this close to the ground touch it
    tilt_deg : the support polygon must hold the centre of mass through a tilt of this much (its
        margin is the centre's height times tan(tilt), at least ``band``): a polygon that holds it
        by a millimetre is a knife edge, which the simulator's contact compliance tips over
    max_fraction : largest foot, as a fraction of the object's height; taller ones are not added

    Returns
    -------
    The new scene and ``{label: foot height (m)}`` of the feet added; ``{label: "too tall"}``
    records an object that would need more than ``max_fraction``.
    """
    from ovow.export.inertia import mass_properties

    instances = list(scene.instances)
    feet: dict = {}
    for k, inst in enumerate(instances):
        if inst.motion == Motion.DEFORMABLE or not contact.get(inst.label) or not inst.mesh.watertight:
            continue
        world = inst.world_vertices(0)
        pose = inst.poses[0]
        com = pose[:3, :3] @ mass_properties(inst).com + pose[:3, 3]
        margin = max(band, float(com[2] - world[:, 2].min()) * np.tan(np.radians(tilt_deg)))
        h = foot_height(world, com, band, margin)
        if h == 0.0:
            continue
        if h > max_fraction * float(np.ptp(world[:, 2])):
            feet[inst.label] = "too tall"
            continue
        others = [o for o in instances if o is not inst and o.motion != Motion.DEFORMABLE]
        footed = _with_foot(inst, world, h, others)
        if footed is not None:
            instances[k] = footed
            feet[inst.label] = h
    return scene.with_instances(instances), feet


def _with_foot(inst: Instance, world: np.ndarray, h: float, others: list[Instance]) -> Instance | None:
    """``inst`` with the foot up to ``h`` above its lowest point united with its mesh (frame 0 world), or None when it fails."""
    from ovow.solids import hull, solid

    bottom = world[:, 2].min()  # on the ground within the contact tolerance: the foot ends there too
    body = solid(world, inst.mesh.faces, "object feet")
    # a foot under each part of the object below h, not one hull under them all: a dumbbell lying on
    # its discs gets a pad under each disc (their hull still holds its centre of mass), where one hull
    # laid a plate under its bar from disc to disc, 2-3 cm below the bar (suite 4d seeds 1, 6, 9, 10)
    # 0.1 mm above h: a face lying at h (a can's bottom above the lump it rests on) is part of the foot
    below = body.trim_by_plane((0.0, 0.0, -1.0), -(bottom + h + 1e-4))
    foot = None
    for part in below.decompose():
        points = np.asarray(part.to_mesh().vert_properties, np.float64)[:, :3]
        floor = points.copy()
        floor[:, 2] = bottom
        pad = hull(np.concatenate([points, floor]), "object feet")
        foot = pad if foot is None else foot + pad
    if foot is None:
        return None
    low = np.asarray(below.to_mesh().vert_properties, np.float64)[:, :3]
    lo, hi = low.min(axis=0), low.max(axis=0)
    for other in others:  # the space under the object may be a neighbour's: the foot does not take it
        v = other.world_vertices(0)
        if (v.max(axis=0) >= lo).all() and (v.min(axis=0) <= hi).all():
            foot = foot - solid(v, other.mesh.faces, "object feet")
    parts = (body + foot).decompose()
    if not parts:
        return None
    out = max(parts, key=lambda m: m.volume()).to_mesh()
    new_world = np.asarray(out.vert_properties, np.float64)[:, :3]
    pose = inst.poses[0]
    local = (new_world - pose[:3, 3]) @ pose[:3, :3]
    colors = None
    if inst.mesh.vertex_colors is not None:  # each new vertex takes its nearest old vertex's colour
        from scipy.spatial import cKDTree

        colors = inst.mesh.vertex_colors[cKDTree(world).query(new_world)[1]]
    try:
        mesh = Mesh(local, np.asarray(out.tri_verts, np.int64), vertex_colors=colors)
    except ValueError:
        return None
    if not mesh.watertight or mesh.volume <= 0:
        return None
    return dataclasses.replace(inst, mesh=mesh)
