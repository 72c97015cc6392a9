"""Shared volume of two reconstructions: to the lower object when stacked, split when side by side."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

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


def test_a_raised_upper_object_is_cut_even_when_the_overlap_is_thin_across():
    # a can standing on a book's edge (filled down to a plane above the floor) sinks 1 cm into it
    # over a 4.5 cm-wide strip: thinner across than along gravity, but the raised bottom says stacked
    lower = _box("book_0", (0.2, 0.2, 0.04), (0, 0, 0.02))
    upper = _box("can_1", (0.06, 0.06, 0.14), (0.085, 0.0, 0.10))
    out, notes = resolve_overlaps([lower, upper], Ground())
    assert out[0] is lower and len(notes) == 1 and "can_1 cut by book_0" in notes[0]
    w = out[1].world_vertices(0)
    np.testing.assert_allclose(w[w[:, 0] < 0.1 - 1e-6, 2].min(), 0.04, atol=1e-6)  # on the book's top
    assert out[1].mesh.watertight


def test_side_by_side_objects_each_give_up_half():
    a = _box("box_0", (0.1, 0.1, 0.1), (0, 0, 0.05))
    b = _box("box_1", (0.1, 0.1, 0.08), (0.08, 0.01, 0.04), motion="rigid")  # 2 cm into box_0, a mover
    out, notes = resolve_overlaps([a, b], Ground())
    assert len(notes) == 1 and "split" in notes[0]
    # the shared block is 2 x 9 x 8 cm and each keeps its own half; box_0 also loses the 2 cm lip
    # above box_1 beyond the plane, which would otherwise rest on box_1
    assert out[0].mesh.volume == pytest.approx(a.mesh.volume - 0.01 * 0.09 * 0.10, rel=1e-5)
    assert out[1].mesh.volume == pytest.approx(b.mesh.volume - 0.01 * 0.09 * 0.08, rel=1e-5)
    wa, wb = out[0].world_vertices(0), out[1].world_vertices(0)
    assert wa[:, 2].max() == pytest.approx(0.10) and wb[:, 0].max() == pytest.approx(0.13)
    assert (wa[wa[:, 0] > 0.04 + 1e-6, 1] <= -0.04 + 1e-6).all()  # beyond the plane only where box_1 is not
    # nothing is shared any more: box_1's vertices facing box_0 lie on the plane x = 4 cm or outside box_0
    inside = (np.abs(wb[:, 1]) < 0.05 - 1e-6) & (wb[:, 2] < 0.1 - 1e-6) & (wb[:, 2] > 1e-6)
    assert (wb[inside, 0] >= 0.04 - 1e-6).all()
    for inst in out:
        assert inst.mesh.watertight and inst.mesh.vertex_colors is not None
    np.testing.assert_allclose(out[1].poses, b.poses)  # the mover keeps its motion


def _top(lo, hi, z, step=0.002):
    """Seen points of a top face over ``lo``..``hi`` (x, y) at height ``z``."""
    x, y = np.meshgrid(np.arange(lo[0], hi[0], step), np.arange(lo[1], hi[1], step))
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


def test_shared_volume_under_one_objects_seen_surface_goes_to_it():
    a = _box("bowl_0", (0.1, 0.1, 0.1), (0, 0, 0.05))
    b = _box("cone_1", (0.1, 0.1, 0.08), (0.08, 0.01, 0.04))
    # the camera saw all of the cone's top, over the shared block; of the bowl only the half away from the cone:
    # its far side (the shared block) is its filled-in back, reaching into the cone's hidden foot
    seen = {"bowl_0": _top((-0.05, -0.05), (0.0, 0.05), 0.1), "cone_1": _top((0.03, -0.04), (0.13, 0.06), 0.08)}
    out, notes = resolve_overlaps([a, b], Ground(), seen=seen)
    assert len(notes) == 1 and "bowl_0 cut by cone_1" in notes[0] and "100 % under cone_1" in notes[0], notes
    assert out[1] is b
    # the bowl loses the shared block and its 2 cm lip above it (which the cone would be stacked under); the
    # lip is cut over the samples of the block, a millimetre inside its sides
    assert out[0].mesh.volume == pytest.approx(a.mesh.volume - 0.02 * 0.09 * 0.10, rel=1e-2)
    w = out[0].world_vertices(0)
    assert not ((w[:, 0] > 0.032) & (w[:, 1] > -0.038) & (w[:, 1] < 0.048)).any()  # nothing left over the block
    assert out[0].mesh.watertight and out[0].mesh.vertex_colors is not None
    # both tops seen over the shared block: neither is more trustworthy, the block is split
    seen["bowl_0"] = _top((-0.05, -0.05), (0.05, 0.05), 0.1)
    out, notes = resolve_overlaps([a, b], Ground(), seen=seen)
    assert len(notes) == 1 and "split" in notes[0] and "under their seen surfaces" in notes[0], notes


def test_the_split_is_the_same_in_any_world_frame():
    a = _box("box_0", (0.1, 0.1, 0.1), (0, 0, 0.05))
    b = _box("box_1", (0.1, 0.1, 0.1), (0.085, 0.0, 0.05))
    T = make_pose(R=Rotation.from_euler("xyz", [30, -20, 75], degrees=True).as_matrix(), t=[0.3, -1.0, 2.0])
    moved = [dataclasses.replace(i, poses=T @ i.poses) for i in (a, b)]
    ground = Ground(T[:3, 2], -float(T[:3, 2] @ T[:3, 3]))
    out, _ = resolve_overlaps(moved, ground)
    ref, _ = resolve_overlaps([a, b], Ground())
    for x, y in zip(out, ref):
        assert x.mesh.volume == pytest.approx(y.mesh.volume, rel=5e-3)  # up to the directions sampled


def test_apart_or_touching_objects_are_left_alone():
    a = _box("box_0", (0.1, 0.1, 0.1), (0, 0, 0.05))
    b = _box("box_1", (0.1, 0.1, 0.1), (0.1, 0, 0.05))  # faces touch, nothing shared
    out, notes = resolve_overlaps([a, b], Ground())
    assert out == [a, b] and notes == []


def test_a_solid_object_gives_way_to_a_deformable():
    """A deformable keeps its one topology; the block it lies in at frame 0 is cut to its underside."""
    block = _box("block_0", (0.05, 0.1, 0.068), (0, 0, 0.034))
    m = trimesh.creation.box((0.3, 0.06, 0.02))
    poses = make_pose(t=(0, 0, 0.073))[None].repeat(3, 0)  # its underside 5 mm inside the block's top
    slab = Instance("slab_1", "deformable", Mesh(m.vertices, m.faces), poses,
                    vertices=np.repeat(np.asarray(m.vertices)[None], 3, 0))
    out, notes = resolve_overlaps([block, slab], Ground())
    assert out[1] is slab and len(notes) == 1 and "block_0 cut by slab_1" in notes[0]
    w = out[0].world_vertices(0)
    # it ends on the slab's underside (6.3 cm) and keeps its top (6.8 cm) where the slab does not reach
    inside = trimesh.Trimesh(w, out[0].mesh.faces).contains([[0, 0, 0.062], [0, 0, 0.065], [0, 0.04, 0.066]])
    assert inside.tolist() == [True, False, True]
    assert out[0].mesh.volume == pytest.approx(block.mesh.volume - 0.05 * 0.06 * 0.005, rel=1e-5)
    assert out[0].mesh.watertight


def _sponge(centre, size=(0.1, 0.1, 0.1)):
    m = trimesh.creation.box(size)
    return Instance("sponge_1", "deformable", Mesh(m.vertices, m.faces), make_pose(t=centre)[None].repeat(3, 0),
                    vertices=np.repeat(np.asarray(m.vertices)[None], 3, 0))


def test_a_thin_layer_shared_with_a_deformable_is_cut_too():
    # a pusher 0.5 mm inside a sponge's side shares 0.7 % of itself: too little to touch two solids,
    # but a flex started there springs out and pushes the pusher over
    pusher = _box("pusher_0", (0.06, 0.1, 0.12), (0.0795, 0, 0.06))
    sponge = _sponge((0, 0, 0.05))
    untouched, _ = resolve_overlaps([pusher, _box("box_2", (0.1, 0.1, 0.1), (0, 0, 0.05))], Ground())
    assert untouched[0] is pusher  # solids sharing 0.7 % are left alone
    out, notes = resolve_overlaps([pusher, sponge], Ground())
    assert out[1] is sponge and len(notes) == 1 and "pusher_0 cut by sponge_1 (5.00 cm^3" in notes[0]
    assert out[0].mesh.volume == pytest.approx(pusher.mesh.volume - 0.0005 * 0.1 * 0.1, rel=1e-5)
    w = out[0].world_vertices(0)
    assert w[w[:, 2] < 0.1 - 1e-9, 0].min() == pytest.approx(0.05)  # beside the sponge it ends on its side


def test_assembly_leaves_no_solid_inside_a_deformable():
    """Placing moves solids (levelled, lifted, dropped); whatever then lies in a soft object is cut by it."""
    from ovow.physics.assemble import assemble
    from ovow.scene import Camera, Scene
    from ovow.synth.toy import look_at

    block = _box("block_0", (0.04, 0.1, 0.2), (0.0695, 0, 0.1))  # 0.5 mm into the sponge's side
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    camera = Camera.static(K, 3, 320, 240, world_to_camera=look_at([0.0, -0.6, 0.4], [0.0, 0, 0.05]))
    placed = assemble(Scene((block, _sponge((0, 0, 0.05))), camera, Ground()), ground="scene")
    cuts = placed.meta["assembly"]["deformable_cuts"]
    assert len(cuts) == 1 and "block_0 cut by sponge_1" in cuts[0]
    b, s = placed.instances
    w = b.world_vertices(0)
    assert w[w[:, 2] < 0.1 - 1e-9, 0].min() == pytest.approx(s.world_vertices(0)[:, 0].max(), abs=1e-7)
    assert b.mesh.watertight and b.mesh.volume == pytest.approx(block.mesh.volume - 0.0005 * 0.1 * 0.1, rel=1e-5)
