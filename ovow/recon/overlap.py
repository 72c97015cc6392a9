"""Resolve interpenetration between reconstructed static objects (before assembly).

Each object's unseen volume is completed on its own (down to its support, by symmetry),
so where objects stand close or are stacked, two completions can claim the same space,
and a simulator then pushes them apart violently. The volume two static objects share
is given to the one with the **lower top**: in a stack that is the object below, whose
sides were observed around the shared region, while the upper object's part there is the
fill below what the camera saw; side by side, the taller object's completion is what ran
into its neighbour. The other mesh becomes ``it - lower`` (manifold3d boolean difference),
so a stacked object ends on the surface of the one below it. Tops, not bottoms, decide:
an upper object filled down to the floor has the same bottom as the one it stands on.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ovow.errors import require
from ovow.scene import Ground, Instance, Mesh, Motion

#: shared volume (fraction of the smaller object) below which two objects are left alone
MIN_SHARED = 0.01


def _world(inst: Instance) -> np.ndarray:
    return inst.world_vertices(0)


def _manifold(manifold3d, vertices: np.ndarray, faces: np.ndarray):
    return manifold3d.Manifold(manifold3d.Mesh(vertices.astype(np.float32), faces.astype(np.uint32)))


def _colours(old: Instance, new_world: np.ndarray) -> np.ndarray | None:
    """Vertex colours for the cut mesh: each new vertex takes its nearest old vertex's colour."""
    if old.mesh.vertex_colors is None:
        return None
    from scipy.spatial import cKDTree

    _, idx = cKDTree(_world(old)).query(new_world)
    return old.mesh.vertex_colors[idx]


def _cut(manifold3d, upper: Instance, lower: Instance) -> Instance | None:
    """``upper`` minus ``lower`` (both at their constant pose), or None when the cut fails."""
    a = _manifold(manifold3d, _world(upper), upper.mesh.faces)
    b = _manifold(manifold3d, _world(lower), lower.mesh.faces)
    parts = (a - b).decompose()
    if not parts:
        return None
    part = max(parts, key=lambda m: m.volume())
    mesh = part.to_mesh()
    world = np.asarray(mesh.vert_properties, np.float64)[:, :3]
    faces = np.asarray(mesh.tri_verts, np.int64)
    pose = upper.poses[0]
    local = (world - pose[:3, 3]) @ pose[:3, :3]
    try:
        cut = Mesh(local, faces, vertex_colors=_colours(upper, world))
    except ValueError:
        return None
    if not cut.watertight or cut.volume <= 0:
        return None
    return dataclasses.replace(upper, mesh=cut)


def resolve_overlaps(instances: list[Instance], support: Ground | None) -> tuple[list[Instance], list[str]]:
    """Static instances with shared volume: the one with the higher top is cut by the other.

    Returns the new instance list (same order) and a note per cut made or refused.
    """
    manifold3d = require("manifold3d", "overlap removal")
    up = np.array([0.0, 0.0, 1.0]) if support is None else support.normal
    out = list(instances)
    notes: list[str] = []
    static = [i for i, inst in enumerate(out) if inst.motion == Motion.STATIC]
    for ai, i in enumerate(static):
        for j in static[ai + 1 :]:
            wi, wj = _world(out[i]), _world(out[j])
            if (wi.max(0) < wj.min(0)).any() or (wj.max(0) < wi.min(0)).any():
                continue  # boxes apart: nothing shared
            mi = _manifold(manifold3d, wi, out[i].mesh.faces)
            mj = _manifold(manifold3d, wj, out[j].mesh.faces)
            shared = (mi ^ mj).volume()
            if shared <= MIN_SHARED * min(mi.volume(), mj.volume()):
                continue
            upper, lower = (i, j) if (wi @ up).max() > (wj @ up).max() else (j, i)
            cut = _cut(manifold3d, out[upper], out[lower])
            label_u, label_l = out[upper].label, out[lower].label
            if cut is None:
                notes.append(f"{label_u} and {label_l} share {shared * 1e6:.0f} cm^3; the cut failed, left as is")
                continue
            out[upper] = cut
            notes.append(f"{label_u} cut by {label_l} ({shared * 1e6:.0f} cm^3 shared)")
    return out, notes
