"""Completion of the hidden side (ovow.recon.completion): revolution, cavities, occlusion by what rests on top."""

from __future__ import annotations

import numpy as np
import pytest

from ovow.recon.geometry import render_rgbd, transform
from ovow.recon.mesh import MeshConfig, reconstruct_mesh
from ovow.scene import Camera, Ground, Mesh
from ovow.synth.toy import look_at

#: one oblique view from 35 degrees of elevation, as the benchmark scenes' cameras
_K = np.array([[260.0, 0, 99.5], [0, 260.0, 99.5], [0, 0, 1]])


def _camera(target=(0.0, 0.0, 0.04), distance=0.45, elevation=35.0, azimuth=20.0) -> Camera:
    el, az = np.radians(elevation), np.radians(azimuth)
    eye = np.asarray(target) + distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return Camera(_K[None], look_at(eye, target)[None], 200, 200)


def _solid(m) -> Mesh:
    mesh = m.to_mesh()
    return Mesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts))


def _slab() -> Mesh:
    import manifold3d

    return _solid(manifold3d.Manifold.cube([3.0, 3.0, 0.02], True).translate([0, 0, -0.01]))


# positional segments: manifold3d 3.x names the argument circular_segments, 4.x quality
def _tube(radius=0.04, height=0.09, wall=0.005, floor=0.0) -> Mesh:
    """An upright cylinder with a cavity from the top down to ``floor`` (0: a through hole), base at z = 0."""
    import manifold3d

    outer = manifold3d.Manifold.cylinder(height, radius, -1.0, 64)
    hole = manifold3d.Manifold.cylinder(height, radius - wall, -1.0, 64).translate([0, 0, floor])
    return _solid(outer - hole)


def _tray(size=(0.19, 0.16, 0.032), wall=0.005, floor=0.005) -> Mesh:
    """An open box (walls and floor ``wall`` and ``floor`` thick), base at z = 0."""
    import manifold3d

    outer = manifold3d.Manifold.cube(size, True).translate([0, 0, size[2] / 2])
    inner = manifold3d.Manifold.cube([size[0] - 2 * wall, size[1] - 2 * wall, size[2]], True)
    return _solid(outer - inner.translate([0, 0, floor + size[2] / 2]))


def _box(size) -> Mesh:
    import manifold3d

    return _solid(manifold3d.Manifold.cube(size, True).translate([0, 0, size[2] / 2]))


def _view(meshes, camera):
    """Ray-cast RGB-D of meshes (placed at identity) on a table slab, and the masks of mesh k."""
    poses = np.repeat(np.eye(4)[None, None], len(meshes) + 1, axis=0)
    seq = render_rgbd([*meshes, _slab()], poses, camera)
    return seq, lambda k: np.stack([f.mask == k + 1 for f in seq])


def _with_and_without(seq, camera, mask, truth: Mesh, **variant) -> tuple:
    """Meshes of one view with the default config and with ``variant`` changed, and their IoUs with ``truth``:
    (mesh, pose, iou, other, other_pose, other_iou)."""
    mesh, pose = reconstruct_mesh(seq, camera, mask, 0, support=Ground())
    other, other_pose = reconstruct_mesh(seq, camera, mask, 0, support=Ground(), config=MeshConfig(**variant))
    assert mesh.watertight
    return mesh, pose, _iou(mesh, pose, truth), other, other_pose, _iou(other, other_pose, truth)


def _iou(mesh: Mesh, pose, truth: Mesh) -> float:
    import manifold3d

    def solid(m, p):
        return manifold3d.Manifold(manifold3d.Mesh(transform(m.vertices, p).astype(np.float32),
                                                   m.faces.astype(np.uint32)))

    a, b = solid(mesh, pose), solid(truth, np.eye(4))
    return (a ^ b).volume() / (a + b).volume()


@pytest.fixture(scope="module")
def tube_view():
    tube = _tube()
    seq, masks = _view([tube], _camera())
    return tube, seq, masks(0)


def test_tube_cavity_is_continued_behind_its_near_wall(tube_view):
    """The lower cavity no view sees (behind the near wall) is emptied: the tube is not filled solid."""
    tube, seq, masks = tube_view
    camera = _camera()
    mesh, pose = reconstruct_mesh(seq, camera, masks, 0, support=Ground())
    plain, plain_pose = reconstruct_mesh(seq, camera, masks, 0, support=Ground(),
                                         config=MeshConfig(revolution_completion=False))
    assert mesh.watertight
    iou, iou_plain = _iou(mesh, pose, tube), _iou(plain, plain_pose, tube)
    assert iou > 0.6 and iou > iou_plain + 0.15, (iou, iou_plain)  # 0.67 (0.63 before the fitted axis)
    # the cavity stops above the support: a hidden floor ``cavity_floor`` thick is kept
    import trimesh

    tm = trimesh.Trimesh(transform(mesh.vertices, pose), mesh.faces)
    assert tm.contains([[0.0, 0.0, 0.5 * MeshConfig().cavity_floor]])[0]
    assert not tm.contains([[0.0, 0.0, 0.03]])[0]


def test_revolution_axis_and_radii_come_from_the_seen_outside(tube_view):
    """The axis is fitted to the near outside (not pulled by the far wall's inside, seen through the
    opening), and the outside radius and wall thickness are measured from the depth samples."""
    from ovow.recon.completion import _revolution_axis, _seen_radii
    from ovow.recon.geometry import backproject
    from ovow.scene import invert_se3

    tube, seq, masks = tube_view
    camera = _camera()
    pts, _ = backproject(seq[0].depth, camera.K[0], masks[0])
    world = transform(pts, invert_se3(camera.world_to_camera[0]))
    eye = invert_se3(camera.world_to_camera[0])[:3, 3]
    up, voxel = np.array([0.0, 0.0, 1.0]), 0.002
    axis = _revolution_axis(world, up, np.array([0.002, -0.0015, 0.0]), eye, voxel)
    assert np.linalg.norm(axis[:2]) < 3e-4, axis
    outer, wall = _seen_radii(world, np.zeros(3), up, eye, 0.0, 50, voxel)
    seen = np.isfinite(outer)
    assert seen.sum() > 30 and np.abs(outer[seen] - 0.04).max() < 1e-3
    assert wall == pytest.approx(0.005, abs=1e-3)


@pytest.mark.parametrize("size, at", [([0.12, 0.03, 0.045], [0.09, 0.03, 0.0]), ([0.03, 0.12, 0.07], [0.06, 0.0, 0.0])],
                         ids=["beside", "across"])
def test_a_pipe_half_hidden_by_a_neighbour_is_still_hollow(size, at):
    """A box in front hides the lower half of each ring behind the near wall (beside the axis, or across it):
    the hidden interior is still grown, as far as without the box (it was blocked at the first hidden voxel
    and the pipe came out half solid; then at rings hidden over half their voxels, and across the axis the
    lower half was solid: suite deformable seed 9's tube behind a can, IoU 0.48 against 0.87 now)."""
    tube = _tube()
    box = _box(size)
    box = Mesh(box.vertices + at, box.faces)
    camera = _camera()
    seq, masks = _view([tube, box], camera)
    mesh, pose = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground())
    alone_seq, alone_masks = _view([tube], camera)
    alone, alone_pose = reconstruct_mesh(alone_seq, camera, alone_masks(0), 0, support=Ground())
    iou, iou_alone = _iou(mesh, pose, tube), _iou(alone, alone_pose, tube)
    assert iou > 0.6 and iou > iou_alone - 0.05, (iou, iou_alone)


def test_a_trays_hidden_walls_are_as_thin_as_its_seen_ones():
    """A tray seen over its near wall: the half turn's axis is centred on the seen rim (the least kept volume drew it
    towards the camera) and each hidden face takes its seen twin's TSDF (it lay at the carving margin): the walls
    behind come out 5 mm, not 8-10 (IoU 0.65 -> 0.68, volume 11.5 % -> 1.8 % over)."""
    tray = _tray()
    camera = _camera(target=(0.0, 0.0, 0.015), distance=0.6)
    seq, masks = _view([tray], camera)
    mesh, pose = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground())
    assert _iou(mesh, pose, tray) > 0.67
    assert mesh.volume == pytest.approx(tray.volume, rel=0.05), (mesh.volume, tray.volume)


def test_cup_floor_is_kept():
    cup = _tube(radius=0.04, height=0.09, wall=0.005, floor=0.008)
    camera = _camera()
    seq, masks = _view([cup], camera)
    mesh, pose = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground())
    assert mesh.watertight
    assert _iou(mesh, pose, cup) > 0.5


def test_box_is_not_taken_for_a_surface_of_revolution():
    """The fit test rejects a box: with or without the revolution prior the mesh is the same."""
    box = _box([0.1, 0.06, 0.05])
    camera = _camera(target=(0.0, 0.0, 0.025), azimuth=35.0)
    seq, masks = _view([box], camera)
    with_rev, pose = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground())
    without, _ = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground(),
                                  config=MeshConfig(revolution_completion=False))
    assert np.array_equal(with_rev.faces, without.faces)
    assert np.allclose(with_rev.vertices, without.vertices)
    # among the axes with the fewest violations, the one nearest the seen footprint's centre: letting near ties
    # compete too (symmetry_slack) does not draw it towards the camera, as the least kept volume did (0.94)
    slack, slack_pose = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground(),
                                         config=MeshConfig(symmetry_slack=0.02))
    iou, iou_slack = _iou(with_rev, pose, box), _iou(slack, slack_pose, box)
    assert iou > 0.96 and iou_slack > iou - 0.005, (iou, iou_slack)


def _dumbbell(radius=0.035, length=0.16, bar=0.008) -> Mesh:
    """Two 2 cm discs joined by a bar along x, lying on the discs' rims (the suite's dumbbell), centred over x = y = 0."""
    import manifold3d

    def along_x(r, h, x):
        return manifold3d.Manifold.cylinder(h, r, -1.0, 64, True).rotate([0.0, 90.0, 0.0]).translate([x, 0, radius])

    return _solid(along_x(radius, 0.02, -length / 2) + along_x(radius, 0.02, length / 2) + along_x(bar, length, 0.0))


@pytest.mark.parametrize("azimuth, hide", [(20.0, False), (90.0, True)], ids=["towards-the-camera", "behind-a-box"])
def test_a_dumbbells_bar_is_not_filled_down_to_the_table(azimuth, hide):
    """A dumbbell fails the revolution test about the vertical, and the half turn leaves the space under its bar
    solid wherever one view cannot see it: behind the near disc when the bar points towards the camera, behind a
    box standing in front of its middle (suite 4d seeds 10 and 1, captured: 0.59 / 0.52). About the bar, lying
    half way up its top, it is a surface of revolution: rings seen free above the bar are empty below it too."""
    dumbbell = _dumbbell()
    meshes = [dumbbell]
    if hide:
        box = _box([0.08, 0.04, 0.06])
        meshes.append(Mesh(box.vertices + [0.0, 0.07, 0.0], box.faces))
    camera = _camera(target=(0.0, 0.0, 0.035), azimuth=azimuth)
    seq, masks = _view(meshes, camera)
    mesh, pose, iou, _, _, iou_plain = _with_and_without(seq, camera, masks(0), dumbbell, lying_revolution=False)
    assert iou > 0.6 and iou > iou_plain + 0.1, (iou, iou_plain)
    assert mesh.volume == pytest.approx(dumbbell.volume, rel=0.25), (mesh.volume, dumbbell.volume)


def test_a_box_lying_is_not_taken_for_a_surface_of_revolution_either():
    """A long low box fails the lying test too (its faces turned about a horizontal axis leave H): the mesh is the
    one without it."""
    box = _box([0.16, 0.05, 0.05])
    camera = _camera(target=(0.0, 0.0, 0.025), azimuth=20.0)
    seq, masks = _view([box], camera)
    mesh, _ = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground())
    plain, _ = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground(), config=MeshConfig(lying_revolution=False))
    assert np.array_equal(mesh.faces, plain.faces) and np.allclose(mesh.vertices, plain.vertices)


def test_what_rests_on_top_is_not_filled_into_the_support():
    """A box standing on a book hides space above the book: that space is not the book's."""
    book = _box([0.22, 0.16, 0.03])
    top = _box([0.08, 0.06, 0.08])
    top = Mesh(top.vertices + [0.0, 0.0, 0.03], top.faces)
    camera = _camera(target=(0.0, 0.0, 0.03), distance=0.6, azimuth=10.0)
    seq, masks = _view([book, top], camera)
    mesh, pose = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground())
    assert mesh.watertight
    assert transform(mesh.vertices, pose)[:, 2].max() < 0.03 + 0.008
    assert _iou(mesh, pose, book) > 0.8
    # with unlimited headroom the space behind the box is filled above the book
    tall, tall_pose = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground(),
                                       config=MeshConfig(occluded_headroom_voxels=1e6))
    assert transform(tall.vertices, tall_pose)[:, 2].max() > 0.05


def _vessel(radius=0.045, height=0.1, neck=0.02, wall=0.005) -> Mesh:
    """A flask: a belly ``radius`` wide and a neck ``neck`` wide on top, hollow through a narrow opening."""
    import manifold3d

    def cyl(h, r, z):
        return manifold3d.Manifold.cylinder(h, r, -1.0, 64).translate([0, 0, z])

    body = cyl(height, radius, 0.0) + cyl(0.03, neck, height)
    hollow = cyl(height - 2 * wall, radius - wall, wall) + cyl(0.03 + wall, neck - wall, height - wall)
    return _solid(body - hollow)


def test_a_vessel_belly_is_hollow_behind_its_narrow_neck():
    """Free space seen through the neck is grown under the whole hidden wall, not only below the opening."""
    flask = _vessel()
    camera = _camera(target=(0.0, 0.0, 0.06), elevation=50.0)
    seq, masks = _view([flask], camera)
    mesh, pose, iou, _, _, iou_solid = _with_and_without(seq, camera, masks(0), flask, vessel_max_wall=0.0)
    assert iou > iou_solid + 0.1, (iou, iou_solid)
    import trimesh

    tm = trimesh.Trimesh(transform(mesh.vertices, pose), mesh.faces)
    assert not tm.contains([[-0.025, 0.0, 0.05]])[0]  # in the belly, beyond the neck's radius


def test_a_thick_ring_is_not_taken_for_a_vessel():
    """A hole bounded by a wall thicker than ``vessel_max_wall`` (a torus, a thick washer) is not hollowed."""
    ring = _tube(radius=0.06, height=0.04, wall=0.03)
    camera = _camera(target=(0.0, 0.0, 0.02))
    seq, masks = _view([ring], camera)
    mesh, _ = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground())
    plain, _ = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground(), config=MeshConfig(vessel_max_wall=0.0))
    assert np.array_equal(mesh.faces, plain.faces) and np.allclose(mesh.vertices, plain.vertices)


def test_a_foot_hidden_behind_a_nearer_object_is_filled_down_to_the_support():
    """A can whose lower half a box in front hides stands on the support: it is not cut at its visible bottom."""
    import manifold3d

    can = _solid(manifold3d.Manifold.cylinder(0.1, 0.035, -1.0, 64).translate([-0.04, 0.0, 0.0]))
    box = _box([0.05, 0.12, 0.06])
    box = Mesh(box.vertices + [0.05, 0.0, 0.0], box.faces)
    camera = _camera(target=(0.0, 0.0, 0.05), azimuth=0.0, elevation=25.0)
    seq, masks = _view([box, can], camera)
    mesh, pose = reconstruct_mesh(seq, camera, masks(1), 0, support=Ground())
    cut, cut_pose = reconstruct_mesh(seq, camera, masks(1), 0, support=Ground(),
                                     config=MeshConfig(hidden_foot=False))
    assert mesh.watertight
    assert transform(mesh.vertices, pose)[:, 2].min() < 0.005
    assert transform(cut.vertices, cut_pose)[:, 2].min() > 0.02  # the box hides the can's lower part
    iou, iou_cut = _iou(mesh, pose, can), _iou(cut, cut_pose, can)
    assert iou > 0.8 and iou > iou_cut + 0.15, (iou, iou_cut)


def test_a_thin_walled_bowl_finds_its_half_turn_axis(monkeypatch):
    """A bowl's 5 mm wall turned about an axis a centimetre off lands outside the hidden space, so the
    half-turn search must not step over the axis. Seen from 45 deg, the wide grid alone (first candidates a
    fifth of the object apart) found an axis off the bowl's and the filled-in back doubled it."""
    import ovow.recon.completion as completion
    from ovow.synth.assets import _bowl

    m = _bowl(np.random.default_rng(1))
    bowl = Mesh(np.asarray(m.vertices), np.asarray(m.faces))
    camera = _camera(target=(0.0, 0.0, 0.03), distance=0.5, elevation=45.0)
    seq, masks = _view([bowl], camera)
    mesh, pose = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground())
    monkeypatch.setattr(completion, "_AXIS_FINE_GAIN", np.inf)
    wide, wide_pose = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground())
    iou, iou_wide = _iou(mesh, pose, bowl), _iou(wide, wide_pose, bowl)
    assert iou > 0.6 and iou > iou_wide + 0.3, (iou, iou_wide)  # measured 0.65 / 0.20


def test_a_bowls_underside_is_not_cut_away():
    """Seen from 30 deg a bowl hides its own underside, which curves in below its belly: continued straight down
    from the lowest seen outside (as where a neighbour hides a pipe's), the interior cut through it and the bowl's
    remains began 14 mm above the table (suite deformable seeds 4 and 5: dropped onto it, IoU 0.71 -> 0.08)."""
    from ovow.synth.assets import _bowl

    m = _bowl(np.random.default_rng(1))
    bowl = Mesh(np.asarray(m.vertices), np.asarray(m.faces))
    camera = _camera(target=(0.0, 0.0, 0.03), distance=0.5, elevation=30.0)
    seq, masks = _view([bowl], camera)
    mesh, pose = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground())
    assert transform(mesh.vertices, pose)[:, 2].min() < 0.002
    assert _iou(mesh, pose, bowl) > 0.75  # 0.82; 0.68 cut


def test_a_mug_body_is_revolved_and_its_handle_not_copied_behind_it():
    """A mug seen with its handle in view: the handle leaves H at every test angle, the body at none. Left out
    as an appendage, the body passes the revolution test; with the half turn alone the handle was copied onto
    the hidden back (suite 4d seed 10: a 5 cm fin that the tracker kept out of sight by turning the mug)."""
    import trimesh

    from ovow.synth.assets import library_asset

    shape = library_asset("mug", np.random.default_rng(0)).mesh
    # the library mug's axis and handle, before centring on the bounding box: handle along +x
    axis_x = shape.vertices[:, 0].min() + 0.04
    yaw = np.radians(80.0)  # the handle points 60 degrees to the side of the camera (azimuth 20)
    pose = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])
    pose[:3, 3] = pose[:3, :3] @ [-axis_x, 0.0, 0.0] + [0.0, 0.0, shape.extents[2] / 2]
    mug = Mesh(transform(np.asarray(shape.vertices), pose), np.asarray(shape.faces))
    camera = _camera(target=(0.0, 0.0, 0.05), distance=0.5)
    seq, masks = _view([mug], camera)
    mesh, mesh_pose, iou, plain, plain_pose, iou_plain = _with_and_without(seq, camera, masks(0), mug,
                                                                           revolution_max_appendage=0.0)
    # what sticks out of the body (radius 4 cm) on the side away from the handle: a copy of the handle (measured
    # 2.6 mm, the smoothing of the rim, against 14 mm)
    def fin(m, p):
        v = transform(m.vertices, p)[:, :2]
        away = v @ [np.cos(yaw), np.sin(yaw)] < 0.0
        return float(np.linalg.norm(v[away], axis=1).max()) - 0.04

    assert fin(mesh, mesh_pose) < 0.005 < 0.01 < fin(plain, plain_pose), (fin(mesh, mesh_pose), fin(plain, plain_pose))
    assert iou > iou_plain + 0.15, (iou, iou_plain)  # measured 0.63 against 0.34


@pytest.mark.parametrize("yaw", [0.0, 30.0])
def test_a_square_tile_is_not_taken_for_a_mug(yaw):
    """A square box's corners leave H at the four odd multiples of 45 deg only (a quarter turn maps it onto
    itself): they are no appendage, and the tile is not revolved into a disc."""
    import trimesh

    tile = _box([0.1, 0.1, 0.01])
    tile = Mesh(transform(tile.vertices, trimesh.transformations.rotation_matrix(np.radians(yaw), [0, 0, 1])), tile.faces)
    camera = _camera(target=(0.0, 0.0, 0.005))
    seq, masks = _view([tile], camera)
    mesh, _ = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground())
    plain, _ = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground(), config=MeshConfig(revolution_max_appendage=0.0))
    assert np.array_equal(mesh.faces, plain.faces) and np.allclose(mesh.vertices, plain.vertices)


@pytest.mark.parametrize("shape, box_y, target_z, at_least, measured", [
    ("bowl", -0.03, 0.03, 0.6, "0.66 against 0.40"),
    ("can", -0.02, 0.05, 0.9, "0.94 against 0.66"),
])
def test_a_side_hidden_beyond_the_outline_is_revolved_into_the_space_the_neighbour_hides(shape, box_y, target_z,
                                                                                         at_least, measured):
    """A box in front hides a side of a bowl (a can) beyond the outline of its mask, so the hidden space the mask
    frustum admits ends short of the object: turned into the rest of it, the seen surface leaves H and the object
    failed the revolution test (80 % off on suite 4d seed 8's bowl, GT masks). Counting the space the box hides
    as not seen free, it revolves, and its rings reach behind the box."""
    import manifold3d

    from ovow.synth.assets import _bowl

    if shape == "bowl":
        m = _bowl(np.random.default_rng(1))
        truth = Mesh(np.asarray(m.vertices), np.asarray(m.faces))
    else:
        truth = _solid(manifold3d.Manifold.cylinder(0.1, 0.04, -1.0, 64))
    box = _box([0.04, 0.06, 0.14 if shape == "can" else 0.12])
    box = Mesh(box.vertices + [0.09 if shape == "can" else 0.1, box_y, 0.0], box.faces)
    camera = _camera(target=(0.0, 0.0, target_z), distance=0.5, elevation=35.0, azimuth=0.0)
    seq, masks = _view([truth, box], camera)
    mesh, pose = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground(), others=masks(1))
    plain, plain_pose = reconstruct_mesh(seq, camera, masks(0), 0, support=Ground(), others=masks(1),
                                         config=MeshConfig(revolution_behind_others=False))
    assert mesh.watertight
    iou, iou_plain = _iou(mesh, pose, truth), _iou(plain, plain_pose, truth)
    assert iou > at_least and iou > iou_plain + 0.2, (iou, iou_plain, measured)


def test_the_revolution_axis_is_fitted_to_the_rim_of_a_top_face(monkeypatch):
    """Where a neighbour hides most of a can's wall, each height slab shows a short arc of it, and the top slab is
    mostly the can's top face: points at every radius, through which a circle fits about as well anywhere. Fitted
    to all of them, the axis came out 5.8 mm off here (suite 4d seed 3's can: 5.6 mm); to the top slab's outside,
    1.0 mm."""
    import ovow.recon.completion as completion

    rng = np.random.default_rng(0)
    radius, voxel = 0.04, 0.002
    turn, height = rng.uniform(-np.radians(15), np.radians(15), 900), rng.uniform(0.0, 0.085, 900)
    wall = np.stack([radius * np.cos(turn), radius * np.sin(turn), height], 1) + rng.normal(0, 0.001, (900, 3))
    r, t = radius * np.sqrt(rng.uniform(0, 1, 1700)), rng.uniform(-np.pi / 2, np.pi / 2, 1700)
    top = np.stack([r * np.cos(t), r * np.sin(t), np.full(1700, 0.1)], 1) + rng.normal(0, 0.002, (1700, 3))
    points, up, eye = np.concatenate([wall, top]), np.array([0.0, 0.0, 1.0]), np.array([1.2, 0.0, 0.6])
    start = np.array([0.0013, 0.0, 0.0])  # the half-turn search's axis, 1.3 mm off
    fitted = completion._revolution_axis(points, up, start, eye, voxel)
    monkeypatch.setattr(completion, "_TOP_RIM_VOXELS", np.inf)
    everything = completion._revolution_axis(points, up, start, eye, voxel)
    off, off_all = np.linalg.norm(fitted[:2]), np.linalg.norm(everything[:2])
    assert off < 0.0015 < 0.004 < off_all, (off, off_all)


def _outside(mesh: Mesh, pose, truth: Mesh) -> float:
    """m^3 of the mesh (posed) outside ``truth`` (at identity)."""
    import manifold3d

    def solid(v, f):
        return manifold3d.Manifold(manifold3d.Mesh(np.asarray(v, np.float32), np.asarray(f, np.uint32)))

    return (solid(transform(mesh.vertices, pose), mesh.faces) - solid(truth.vertices, truth.faces)).volume()


def test_a_box_behind_a_pole_is_not_completed_past_its_seen_faces():
    """A pole in front of a box's front corner hides both the space in front of the corner and, rotated, the
    shadow behind the box: the half turn keeps both, fins past the box's faces. The seen surface, its half turn
    and both dropped onto the support bound the completion (measured: 45 cm^3 outside the box against 171)."""
    import manifold3d

    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    box = _box([0.1, 0.1, 0.08])
    box = Mesh(box.vertices @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T, box.faces)
    pole = _solid(manifold3d.Manifold.cylinder(0.09, 0.02, -1.0, 48).translate([0.1, 0.0, 0.0]))
    camera = _camera(target=(0.0, 0.0, 0.04), azimuth=0.0, elevation=30.0)
    seq, masks = _view([box, pole], camera)
    mesh, pose, iou, plain, plain_pose, iou_plain = _with_and_without(seq, camera, masks(0), box, symmetric_hull=False)
    volume = 0.1 * 0.1 * 0.08
    assert _outside(mesh, pose, box) < 0.1 * volume < 0.15 * volume < _outside(plain, plain_pose, box)
    assert iou > 0.9 and iou > iou_plain + 0.08, (iou, iou_plain)  # measured 0.93 against 0.81


def _orbit(azimuths, target=(0.0, 0.0, 0.04), distance=0.45, elevation=30.0) -> Camera:
    E = []
    for az in np.radians(azimuths):
        el = np.radians(elevation)
        eye = np.asarray(target) + distance * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        E.append(look_at(eye, target))
    return Camera(np.repeat(_K[None], len(E), axis=0), np.stack(E), 200, 200)


def test_a_side_hidden_at_the_anchor_is_taken_from_the_views_that_see_it():
    """A pole beside a box hides the box's end at the anchor; the orbiting camera sees the box's top there later.
    The space under what the views see is the box's (it lies outside the anchor's mask), and the half-turn axis is
    placed with the whole seen surface, not the anchor's part of it (which puts it 1 cm off and cuts the end)."""
    import manifold3d

    box = _box([0.1, 0.14, 0.07])
    pole = _solid(manifold3d.Manifold.cylinder(0.12, 0.03, -1.0, 48).translate([0.1, 0.06, 0.0]))
    camera = _orbit([0, -15, -30, -45, -60])
    meshes = [box, pole, _slab()]
    seq = render_rgbd(meshes, np.repeat(np.repeat(np.eye(4)[None, None], 5, axis=1), 3, axis=0), camera)
    masks, others = (np.stack([f.mask == k for f in seq]) for k in (1, 2))
    mesh, pose = reconstruct_mesh(seq, camera, masks, 0, support=Ground(), others=others)
    plain, plain_pose = reconstruct_mesh(seq, camera, masks, 0, support=Ground(), others=others,
                                         config=MeshConfig(view_admission=False, axis_all_views=False))
    assert mesh.watertight
    iou, iou_plain = _iou(mesh, pose, box), _iou(plain, plain_pose, box)
    assert iou > 0.93 and iou > iou_plain + 0.08, (iou, iou_plain)  # measured 0.96 against 0.82
    # the box's end behind the pole is there: the true surface lies near the mesh everywhere (measured: 90th
    # percentile 1.9 mm against 19)
    from ovow.surfaces import SurfaceSamples, nearest_surface_distance

    truth = SurfaceSamples.build(box.vertices, box.faces, 5000).points(box.vertices)
    far = [np.percentile(nearest_surface_distance(transform(m.vertices, p), m.faces, truth), 90)
           for m, p in ((mesh, pose), (plain, plain_pose))]
    assert far[0] < 0.004 < 0.01 < far[1], far
