"""Collision hulls fitted against neighbours (ovow.export.hullfit): separating planes, clipping, scenes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from ovow import Instance, Mesh
from ovow.export.collision import HullSet, collision_report, scene_hulls
from ovow.export.hullfit import HullFitConfig, clip_hull, fit_hulls, rest_frames, separating_plane
from ovow.physics.verify import verify
from ovow.scene import Scene, edges_watertight, make_pose
from ovow.synth.toy import toy_scene


def _box(size, centre=(0.0, 0.0, 0.0), angle=0.0):
    m = trimesh.creation.box(size)
    R = trimesh.transformations.rotation_matrix(angle, [0, 0, 1])[:3, :3]
    return np.asarray(m.vertices) @ R.T + centre, np.asarray(m.faces)


def _scene(*instances) -> Scene:
    base = toy_scene(n_frames=len(instances[0].poses), n_objects=1, seed=0)
    return base.with_instances(list(instances))


def _static_box(label, size, centre, motion="static", n_frames=3):
    m = trimesh.creation.box(size)
    return Instance(label, motion, Mesh(m.vertices, m.faces), make_pose(t=centre)[None].repeat(n_frames, 0))


def test_separating_plane_finds_the_axis_of_least_overlap():
    rng = np.random.default_rng(0)
    for _ in range(5):
        yaw = rng.uniform(0, np.pi)
        a = _box((0.1, 0.1, 0.1), (0, 0, 0), yaw)
        # b overlaps a by 1 cm along a's rotated x axis
        axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        b = _box((0.1, 0.1, 0.1), 0.09 * axis, yaw)
        n, c, depth = separating_plane(a[0], a[1], b[0], b[1])
        assert depth == pytest.approx(0.01, abs=1e-6)
        np.testing.assert_allclose(n, axis, atol=1e-6)
        assert c == pytest.approx(0.045, abs=1e-6)  # half-way through the overlap
    apart = _box((0.1, 0.1, 0.1), (0.12, 0.0, 0.0))
    assert separating_plane(*_box((0.1, 0.1, 0.1)), *apart)[2] == pytest.approx(-0.02, abs=1e-6)


def test_separating_plane_uses_edge_axes():
    # two cubes turned 45 deg about crossing axes meet edge to edge: no face normal separates
    # them as tightly as the cross product of their edges (straight up)
    cube = trimesh.creation.box((0.1, 0.1, 0.1))
    Ra = trimesh.transformations.rotation_matrix(np.pi / 4, [0, 1, 0])[:3, :3]
    Rb = trimesh.transformations.rotation_matrix(np.pi / 4, [1, 0, 0])[:3, :3]
    va, vb = np.asarray(cube.vertices) @ Ra.T, np.asarray(cube.vertices) @ Rb.T + [0.0, 0.0, 0.14]
    n, _, depth = separating_plane(va, cube.faces, vb, cube.faces)
    reach = 0.05 * np.sqrt(2)  # each edge reaches this far from its cube's centre along z
    assert depth == pytest.approx(2 * reach - 0.14, abs=1e-6)
    np.testing.assert_allclose(np.abs(n), [0, 0, 1], atol=1e-6)


def test_clipping_keeps_a_closed_convex_hull():
    v, f = _box((0.1, 0.2, 0.3))
    normal = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    clipped = clip_hull(v, f, normal, 0.0)
    cv, cf = clipped
    assert edges_watertight(cf) and (cv @ normal <= 1e-12).all()
    tm = trimesh.Trimesh(cv, cf)
    assert tm.volume == pytest.approx(0.5 * 0.1 * 0.2 * 0.3, rel=1e-9)  # a plane through the centre halves a box
    assert tm.convex_hull.volume == pytest.approx(tm.volume, rel=1e-9)
    assert clip_hull(v, f, normal, 1.0) == (v, f)
    assert clip_hull(v, f, normal, -1.0) is None


def test_rest_frames_follow_the_motion():
    poses = make_pose(t=[0, 0, 0])[None].repeat(10, 0)
    poses[4:7, 0, 3] = [0.01, 0.02, 0.03]  # moving at frames 4-6, still again from 7
    poses[7:, 0, 3] = 0.03
    assert rest_frames(poses, HullFitConfig()).tolist() == [True] * 3 + [False] * 4 + [True] * 3


def _ell(label, motion="static", n_frames=3):
    """An L: a 20 x 10 x 5 cm slab with a 5 cm-thick, 15 cm-high wall at its -x end. Its convex
    hull spans the notch above the slab."""
    import manifold3d

    slab = manifold3d.Manifold.cube([0.2, 0.1, 0.05]).translate([-0.1, -0.05, 0.0])
    wall = manifold3d.Manifold.cube([0.05, 0.1, 0.15]).translate([-0.1, -0.05, 0.0])
    mesh = (slab + wall).to_mesh()
    m = Mesh(np.asarray(mesh.vert_properties, np.float64)[:, :3], np.asarray(mesh.tri_verts, np.int64))
    return Instance(label, motion, m, make_pose()[None].repeat(n_frames, 0))


def _in_notch(n_frames=3, motion="static"):
    # a 6 cm cube on the slab, in the notch: its mesh only touches the L, the L's hull takes its corner
    return _static_box("box_1", (0.06, 0.06, 0.06), (0.03, 0.0, 0.08), motion=motion, n_frames=n_frames)


def test_hulls_overlapping_where_meshes_touch_are_clipped_apart():
    far = _static_box("box_2", (0.1, 0.1, 0.1), (0.5, 0.0, 0.05))
    scene = _scene(_ell("ell_0"), _in_notch(), far)
    raw = scene_hulls(scene, "hull", cache_dir=False, fit=False)
    (va, fa), (vb, fb) = raw["ell_0"].hulls[0], raw["box_1"].hulls[0]
    assert separating_plane(va, fa, vb + [0.03, 0, 0.08], fb)[2] > 0.01
    fitted = fit_hulls(scene, raw)
    assert fitted["box_2"] is raw["box_2"] and raw["ell_0"].clipped_by == ()
    assert fitted["ell_0"].clipped_by == ("box_1",) and fitted["box_1"].clipped_by == ("ell_0",)
    (va, fa), (vb, fb) = fitted["ell_0"].hulls[0], fitted["box_1"].hulls[0]
    assert separating_plane(va, fa, vb + [0.03, 0, 0.08], fb)[2] <= HullFitConfig().min_depth
    for v, f in (fitted["ell_0"].hulls[0], fitted["box_1"].hulls[0]):
        tm = trimesh.Trimesh(v, f)
        assert edges_watertight(f) and tm.convex_hull.volume == pytest.approx(tm.volume, rel=1e-9)
    assert collision_report(fitted)["objects"]["ell_0"]["clipped_by"] == ["box_1"]
    assert scene_hulls(scene, "hull", cache_dir=False)["box_1"].clipped_by == ("ell_0",)  # the default fits


def test_interpenetrating_meshes_are_not_fitted():
    a = _static_box("box_0", (0.1, 0.1, 0.1), (0.0, 0.0, 0.05))
    b = _static_box("box_1", (0.1, 0.1, 0.1), (0.088, 0.0, 0.05))  # 1.2 cm into box_0: 12 % shared
    scene = _scene(a, b)
    hulls = scene_hulls(scene, "hull", cache_dir=False)
    assert hulls["box_0"].clipped_by == () and hulls["box_1"].clipped_by == ()
    report = verify(scene, collision="hull", cache_dir=False, hulls=hulls)
    assert max(o.penetration for o in report.objects) == pytest.approx(0.012, abs=1e-3) and not report.valid


def test_a_mover_is_fitted_at_the_first_frame_only_when_it_moves():
    poses = _in_notch(n_frames=6).poses.copy()
    poses[1:, 0, 3] = 0.03 + 0.02 * np.arange(1, 6)  # slides out of the notch at 2 cm per frame
    mover = Instance("box_1", "rigid", _in_notch().mesh, poses)
    hulls = scene_hulls(_scene(_ell("ell_0", n_frames=6), mover), "hull", cache_dir=False)
    assert hulls["box_1"].clipped_by == ("ell_0",)
    # the other way round: away at frame 0, sliding into the notch while moving: not clipped
    mover = Instance("box_1", "rigid", mover.mesh, poses[::-1].copy())
    hulls = scene_hulls(_scene(_ell("ell_0", n_frames=6), mover), "hull", cache_dir=False)
    assert hulls["box_1"].clipped_by == () and hulls["ell_0"].clipped_by == ()


def test_fitted_hulls_remove_the_initial_penetration_in_verify():
    scene = _scene(_ell("ell_0"), _in_notch())
    before = verify(scene, collision="hull", cache_dir=False, hulls=scene_hulls(scene, "hull", cache_dir=False, fit=False))
    after = verify(scene, collision="hull", cache_dir=False)
    assert max(o.penetration for o in before.objects) > 0.01 and not before.valid
    assert max(o.penetration for o in after.objects) < 1e-3 and after.valid, after.table()


def _notched_block_and_sponge(sponge_shift: float):
    """A 20 x 10 x 10 cm static block with a 6 cm wide, 4 cm deep notch in its top, and a soft
    cube filling the notch (raised by ``sponge_shift``): the block's one convex hull spans the notch."""
    block = trimesh.creation.box((0.2, 0.1, 0.1))
    notch = trimesh.creation.box((0.06, 0.12, 0.04 + 1e-3), transform=trimesh.transformations.translation_matrix([0, 0, 0.03 + 5e-4]))
    dented = block.difference(notch)
    assert dented.is_watertight
    solid = Instance("wood_block_0", "static", Mesh(dented.vertices, dented.faces), make_pose(t=[0, 0, 0.05])[None].repeat(3, 0))
    cube = trimesh.creation.box((0.06, 0.1, 0.04)).subdivide().subdivide()
    lift = np.array([0.0, 0.0, 0.05 + 0.03 + sponge_shift])
    soft = Instance(
        "foam_sponge_0", "deformable", Mesh(cube.vertices, cube.faces), make_pose(t=lift)[None].repeat(3, 0),
        vertices=np.asarray(cube.vertices)[None].repeat(3, 0),
    )
    hulls = {"wood_block_0": HullSet(((dented.convex_hull.vertices, dented.convex_hull.faces),), "convex_hull", 0.0)}
    return _scene(solid, soft), hulls, soft.world_vertices(0)


def _deepest(hulls, points: np.ndarray, pose: np.ndarray) -> float:
    """How deep (m) the deepest of ``points`` (world) lies inside any of ``hulls`` placed at ``pose``."""
    local = (points - pose[:3, 3]) @ pose[:3, :3]
    depths = []
    for v, f in hulls:
        normals = trimesh.Trimesh(v, f).face_normals
        offsets = np.einsum("ij,ij->i", normals, v[f[:, 0]])
        depths.append((offsets[None] - local @ normals.T).min(axis=1).max())  # > 0: inside this hull
    return float(max(depths))


def test_a_hull_spanning_a_dent_is_clipped_off_the_deformable_in_it():
    scene, hulls, sponge = _notched_block_and_sponge(0.0)
    pose = scene.instances[0].poses[0]
    assert _deepest(hulls["wood_block_0"].hulls, sponge, pose) > 0.03  # the hull holds the sponge 4 cm deep
    fitted = fit_hulls(scene, hulls)["wood_block_0"]
    assert fitted.clipped_by == ("foam_sponge_0",)
    assert _deepest(fitted.hulls, sponge, pose) <= HullFitConfig().min_depth
    # of the planes that free the sponge, the top face pushed down to the notch's floor moves least
    (v, f), = fitted.hulls
    assert trimesh.Trimesh(v, f).volume == pytest.approx(0.2 * 0.1 * 0.06, rel=1e-6)


def test_a_deformable_sunk_into_the_mesh_itself_is_left_for_verify():
    scene, hulls, _ = _notched_block_and_sponge(-0.02)  # 2 cm into the notch's floor: the meshes overlap
    assert fit_hulls(scene, hulls)["wood_block_0"] is hulls["wood_block_0"]
