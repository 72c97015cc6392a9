"""Shared volume of two static reconstructions goes to the lower object (stacking)."""

from __future__ import annotations

import numpy as np
import trimesh

from ovow.recon.overlap import resolve_overlaps
from ovow.scene import Ground, Instance, Mesh, make_pose


def _box(label, size, centre, motion="static"):
    m = trimesh.creation.box(size)
    colours = np.tile([200, 40, 40, 255], (len(m.vertices), 1))
    return Instance(label, motion, Mesh(m.vertices, m.faces, vertex_colors=colours), make_pose(t=centre)[None].repeat(3, 0))


def test_the_upper_object_is_cut_to_rest_on_the_lower():
    lower = _box("book_0", (0.2, 0.2, 0.04), (0, 0, 0.02))
    # a can whose unseen part was filled all the way down to the floor, through the book
    upper = _box("can_1", (0.06, 0.06, 0.14), (0.0, 0.0, 0.07))
    out, notes = resolve_overlaps([lower, upper], Ground())
    assert out[0] is lower and len(notes) == 1 and "can_1 cut by book_0" in notes[0]
    cut = out[1]
    world = cut.world_vertices(0)
    np.testing.assert_allclose(world[:, 2].min(), 0.04, atol=1e-6)  # now ends on the book's top
    np.testing.assert_allclose(world[:, 2].max(), 0.14, atol=1e-6)
    assert cut.mesh.watertight and cut.mesh.volume > 0 and cut.mesh.vertex_colors is not None


def test_apart_touching_or_moving_objects_are_left_alone():
    a = _box("box_0", (0.1, 0.1, 0.1), (0, 0, 0.05))
    b = _box("box_1", (0.1, 0.1, 0.1), (0.1, 0, 0.05))  # faces touch, nothing shared
    c = _box("box_2", (0.1, 0.1, 0.1), (0.02, 0, 0.05), motion="rigid")
    out, notes = resolve_overlaps([a, b, c], Ground())
    assert out == [a, b, c] and notes == []
