"""Mesh stage: watertight solids from masked depth, compared with the ground-truth meshes."""

from __future__ import annotations

import numpy as np
import pytest

from ovow.errors import InputError, ReconstructionError
from ovow.recon.geometry import backproject, render_depth, render_rgbd, sample_surface, transform
from ovow.recon.mesh import MeshConfig, reconstruct_mesh
from ovow.scene import Camera, Ground, Mesh, make_pose
from ovow.synth.toy import look_at, toy_scene


def _slab() -> Mesh:
    import trimesh

    slab = trimesh.creation.box([3.0, 3.0, 0.02])
    slab.apply_translation([0, 0, -0.01])
    return Mesh(slab.vertices, slab.faces)


def _render(meshes, poses, camera):
    """RGB-D frames of meshes on a table slab (the slab gives the background a depth)."""
    T = camera.n_frames
    poses = np.concatenate([np.asarray(poses), np.repeat(np.eye(4)[None, None], T, axis=1)])
    return render_rgbd([*meshes, _slab()], poses, camera)


def _manifold(mesh: Mesh, pose: np.ndarray):
    import manifold3d

    v = transform(mesh.vertices, pose).astype(np.float32)
    return manifold3d.Manifold(manifold3d.Mesh(v, mesh.faces.astype(np.uint32)))


def _compare(mesh, pose, gt_mesh, gt_pose) -> tuple[float, float]:
    """(volume IoU, symmetric mean surface distance in metres) in world."""
    from scipy.spatial import cKDTree

    a, b = _manifold(mesh, pose), _manifold(gt_mesh, gt_pose)
    iou = (a ^ b).volume() / (a + b).volume()
    pa = transform(sample_surface(mesh, 4000)[0], pose)
    pb = transform(sample_surface(gt_mesh, 4000)[0], gt_pose)
    chamfer = 0.5 * (cKDTree(pb).query(pa)[0].mean() + cKDTree(pa).query(pb)[0].mean())
    return iou, chamfer


def _masks(seq, k: int) -> np.ndarray:
    return np.stack([frame.mask == k + 1 for frame in seq])


@pytest.fixture(scope="module")
def single_view():
    scene = toy_scene(n_frames=1, motion="static", n_objects=3, seed=1, size=200)
    inst = scene.instances
    seq = _render([i.mesh for i in inst], np.stack([i.poses for i in inst]), scene.camera)
    return scene, seq


@pytest.mark.parametrize("k", [0, 1])  # box, cylinder
def test_single_view_mesh_is_watertight_and_close_to_truth(single_view, k):
    scene, seq = single_view
    inst = scene.instances[k]
    mesh, pose = reconstruct_mesh(seq, scene.camera, _masks(seq, k), 0, support=Ground())
    assert mesh.watertight and mesh.volume > 0
    assert len(mesh.vertices) <= MeshConfig().max_vertices
    iou, chamfer = _compare(mesh, pose, inst.mesh, inst.poses[0])
    # a single oblique view sees under half the surface: the hidden side comes from the completion
    assert iou > 0.8, iou
    assert chamfer < 0.004, chamfer
    # object frame: centred on the bounding box, world axes
    assert np.allclose(mesh.vertices.min(axis=0), -mesh.vertices.max(axis=0), atol=1e-9)
    assert np.allclose(pose[:3, :3], np.eye(3))


def test_support_is_found_in_the_depth_when_not_given(single_view):
    scene, seq = single_view
    inst = scene.instances[0]
    mesh, pose = reconstruct_mesh(seq, scene.camera, _masks(seq, 0), 0, support=None)
    iou, _ = _compare(mesh, pose, inst.mesh, inst.poses[0])
    assert iou > 0.8, iou
    # the underside was filled down to the table found around the object
    assert abs(transform(mesh.vertices, pose)[:, 2].min()) < 0.003


def test_without_completion_the_shadow_wedge_stays(single_view):
    """The symmetric completion is what removes the unseen wedge behind a box."""
    scene, seq = single_view
    inst = scene.instances[0]
    mesh, pose = reconstruct_mesh(seq, scene.camera, _masks(seq, 0), 0, support=Ground(),
                                  config=MeshConfig(symmetric_completion=False))
    assert mesh.watertight
    assert mesh.volume > 1.15 * inst.mesh.volume


def test_vertex_colours_come_from_the_image(single_view):
    scene, seq = single_view
    mesh, _ = reconstruct_mesh(seq, scene.camera, _masks(seq, 1), 0, support=Ground())
    truth = scene.instances[1].mesh.vertex_colors[0, :3].astype(float)
    assert np.abs(np.median(mesh.vertex_colors[:, :3], axis=0) - truth).max() <= 2


def _bowl() -> Mesh:
    """A hemispherical bowl, 12 cm across, 6 mm wall, opening up, resting on z = 0."""
    import manifold3d

    outer = manifold3d.Manifold.sphere(0.06, 48)
    inner = manifold3d.Manifold.sphere(0.054, 48)
    lower = manifold3d.Manifold.cube([0.2, 0.2, 0.1], True).translate([0, 0, -0.05])
    m = ((outer - inner) ^ lower).translate([0, 0, 0.06]).to_mesh()
    v = np.asarray(m.vert_properties)[:, :3]
    return Mesh(v - [0, 0, 0.03], np.asarray(m.tri_verts))


def test_bowl_keeps_its_hollow():
    bowl = _bowl()
    pose = make_pose(t=[0, 0, 0.03])
    K = np.array([[220.0, 0, 99.5], [0, 220.0, 99.5], [0, 0, 1]])
    # a camera circling above, looking down into the bowl
    eyes = [[0.35 * np.cos(a), 0.35 * np.sin(a), 0.45] for a in np.linspace(0, 2 * np.pi, 6, endpoint=False)]
    E = np.stack([look_at(e, [0, 0, 0.03]) for e in eyes])
    camera = Camera(np.repeat(K[None], len(E), 0), E, 200, 200)
    seq = _render([bowl], pose[None, None].repeat(len(E), 1), camera)
    masks = _masks(seq, 0)
    mesh, est = reconstruct_mesh(seq, camera, masks, 0, support=Ground())
    assert mesh.watertight
    solid = 2 / 3 * np.pi * 0.06**3  # the bowl filled to the rim
    assert mesh.volume < 0.6 * solid, (mesh.volume, bowl.volume)
    iou, chamfer = _compare(mesh, est, bowl, pose)
    assert iou > 0.55 and chamfer < 0.004, (iou, chamfer)


def test_mover_fused_in_its_own_frame():
    """With poses_world every frame adds a side of a moving object, and the pose is composed correctly."""
    scene = toy_scene(n_frames=8, motion="rigid", n_objects=1, seed=3, size=160)
    inst = scene.instances[0]
    seq = _render([inst.mesh], inst.poses[None], scene.camera)
    masks = _masks(seq, 0)
    anchor = 4
    # give the motion relative to an arbitrary object frame: only relative motion matters
    offset = make_pose(t=[0.01, -0.02, 0.005])
    mesh, pose = reconstruct_mesh(seq, scene.camera, masks, anchor, support=Ground(), poses_world=inst.poses @ offset)
    assert mesh.watertight
    iou, chamfer = _compare(mesh, pose, inst.mesh, inst.poses[anchor])
    assert iou > 0.8 and chamfer < 0.004, (iou, chamfer)
    # the returned pose is in the world: the mesh lands on the object's observed points
    pts = transform(backproject(seq[anchor].depth, scene.camera.K[anchor], masks[anchor])[0],
                    scene.camera.camera_to_world(anchor))
    from scipy.spatial import cKDTree

    assert np.median(cKDTree(transform(mesh.vertices, pose)).query(pts)[0]) < 0.003


def test_frames_where_the_object_moved_are_not_carved():
    """Without poses_world only views consistent with the anchor are fused; the mover stays whole."""
    scene = toy_scene(n_frames=6, motion="rigid", n_objects=1, seed=3, size=160)
    inst = scene.instances[0]
    seq = _render([inst.mesh], inst.poses[None], scene.camera)
    mesh, pose = reconstruct_mesh(seq, scene.camera, _masks(seq, 0), 0, support=Ground())
    iou, _ = _compare(mesh, pose, inst.mesh, inst.poses[0])
    assert iou > 0.75, iou


def test_a_view_where_the_object_slid_half_a_centimetre_is_not_carved():
    """Before tracking a mover is fused from the views that agree with the anchor; one where a tube slid 6 mm away
    from the camera lies under 1 cm behind the anchor's surface and was taken, and its carving cut into the tube
    (IoU 0.15 against 0.74; suite 4d seed 11's tube coming to a stop: first mesh 0.23 against 0.79 without the view
    from 5 mm before, and its track and second mesh followed it down)."""
    import trimesh

    from ovow.synth.assets import _difference

    tube = _difference(trimesh.creation.cylinder(radius=0.04, height=0.1, sections=64),
                       trimesh.creation.cylinder(radius=0.035, height=0.15, sections=64))
    tube = Mesh(tube.vertices, tube.faces)
    poses = np.stack([make_pose(t=[0, 0, 0.05]), make_pose(t=[0.0, 0.006, 0.05])])[None]
    K = np.array([[300.0, 0, 128], [0, 300.0, 128], [0, 0, 1]])
    camera = Camera(np.repeat(K[None], 2, axis=0), np.repeat(look_at([0.0, -0.45, 0.4], [0, 0, 0.05])[None], 2, axis=0),
                    256, 256)
    seq = _render([tube], poses, camera)
    ious = {tol: _compare(*reconstruct_mesh(seq, camera, _masks(seq, 0), 0, support=Ground(),
                                            config=MeshConfig(consistency_tol=tol)), tube, poses[0, 0])[0]
            for tol in (MeshConfig().consistency_tol, 0.01)}
    assert ious[MeshConfig().consistency_tol] > 0.7 and ious[0.01] < 0.3, ious


def test_render_depth_matches_geometry():
    scene = toy_scene(n_frames=1, motion="static", n_objects=1, seed=0, size=64)
    inst = scene.instances[0]
    depth, ids = render_depth([inst.mesh], [inst.poses[0]], scene.camera, 0)
    assert depth.dtype == np.float32 and ids.dtype == np.int32
    assert (ids > 0).sum() > 50 and ((depth > 0) == (ids > 0)).all()
    pts = transform(backproject(depth, scene.camera.K[0])[0], scene.camera.camera_to_world(0))
    from scipy.spatial import cKDTree

    surface = transform(sample_surface(inst.mesh, 20000)[0], inst.poses[0])
    assert np.percentile(cKDTree(surface).query(pts)[0], 95) < 0.003


def test_bad_inputs_say_what_is_wrong(single_view):
    scene, seq = single_view
    masks = _masks(seq, 0)
    with pytest.raises(InputError, match="masks must be"):
        reconstruct_mesh(seq, scene.camera, masks[:, :10], 0)
    with pytest.raises(InputError, match="anchor"):
        reconstruct_mesh(seq, scene.camera, masks, 5)
    with pytest.raises(ReconstructionError, match="empty"):
        reconstruct_mesh(seq, scene.camera, np.zeros_like(masks), 0)
    tiny = np.zeros_like(masks)
    tiny[0, 100, 100] = True
    with pytest.raises(ReconstructionError, match="valid depth"):
        reconstruct_mesh(seq, scene.camera, tiny, 0)
    from ovow.io.sequence import ArraySequence

    rgb_only = ArraySequence(np.stack([f.color for f in seq]))
    with pytest.raises(InputError, match="depth"):
        reconstruct_mesh(rgb_only, scene.camera, masks, 0)



def test_grid_centres_and_cropped_distance_field_match_the_whole_grid():
    """The broadcast centres equal the unravelled ones; the distance field cropped to the occupancy's
    box equals the whole grid's within four voxels of it and keeps its sign everywhere."""
    from scipy import ndimage

    import ovow.recon.mesh as M

    grid = M._Grid(np.array([0.1, -0.2, 0.05]), 0.003, (9, 7, 11))
    assert np.allclose(grid.all_centers(), grid.centers(np.arange(np.prod(grid.shape))), atol=1e-6)

    occ = np.zeros((40, 30, 35), bool)
    occ[8:14, 9:20, 0:3] = True  # a thin plate at the grid's border
    occ[8:10, 9:20, 3:22] = True  # and a standing leg: an L
    whole = np.where(occ, 0.5 - ndimage.distance_transform_edt(occ), ndimage.distance_transform_edt(~occ) - 0.5)
    cropped = M._occupancy_sdf(occ)
    near = whole <= 3.5
    assert np.array_equal(cropped[near], whole[near])
    assert np.array_equal(cropped < 0, occ) and (cropped[~near] >= 3.5).all()
    with pytest.raises(ReconstructionError, match="empty"):
        M._occupancy_sdf(np.zeros((4, 4, 4), bool))


def test_voxel_grid_keeps_to_its_budget():
    """A 40 cm object at the fine default voxel would need ~25 M voxels: the voxel coarsens to the budget;
    a 15 cm one keeps the fine voxel; a soft template keeps its own coarser one."""
    import ovow.recon.mesh as M

    up = np.array([0.0, 0.0, 1.0])
    big = np.random.default_rng(0).uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 0.4], (2000, 3))
    config = M.MeshConfig()
    grid = M._Grid.around(big, up, 0.0, config)
    assert grid.voxel > config.voxel_max and np.prod(grid.shape) <= 1.05 * config.max_voxels
    small = big * 0.375  # 15 cm
    extent = np.ptp(small, axis=0).max()
    assert M._Grid.around(small, up, 0.0, config).voxel == pytest.approx(extent * config.voxel_fraction)
    soft = M.MeshConfig(soft_template=True)
    assert M._Grid.around(small, up, 0.0, soft).voxel == pytest.approx(extent * soft.soft_voxel_fraction)


def test_voxel_grid_is_padded_behind_the_seen_points():
    """Seen from a camera at -y, the grid reaches a pad of 0.6 extent behind the points (+y) and 0.15
    extent elsewhere; without a camera it is padded 0.6 on every side."""
    import ovow.recon.mesh as M

    up = np.array([0.0, 0.0, 1.0])
    pts = np.random.default_rng(1).uniform([-0.05, -0.01, 0.0], [0.05, 0.0, 0.1], (2000, 3))  # a seen front face
    config = M.MeshConfig()
    grid = M._Grid.around(pts, up, None, config, eye=np.array([0.0, -0.8, 0.05]))
    lo, hi = grid.origin, grid.origin + grid.voxel * (np.array(grid.shape) - 1)
    extent = np.ptp(pts, axis=0).max()
    behind, front = hi[1] - pts[:, 1].max(), pts[:, 1].min() - lo[1]
    side = pts[:, 0].min() - lo[0]
    assert behind > config.pad_fraction * extent > front and front == pytest.approx(side, abs=2 * grid.voxel)
    assert side < 1.5 * config.pad_side_fraction * extent
    everywhere = M._Grid.around(pts, up, None, config)
    assert pts[:, 0].min() - everywhere.origin[0] > config.pad_fraction * extent


def test_a_pinched_level_set_is_retried_smoothed(monkeypatch):
    """Marching cubes can pinch two solids into one edge shared by four faces (seen on a small
    bracket, 4d seed 0): the surface stage retries on a smoothed field instead of dropping the object."""
    import trimesh

    from ovow.recon import mesh as M
    from ovow.scene import edges_watertight

    box = trimesh.creation.box([0.02, 0.02, 0.02])
    pinched = trimesh.Trimesh(box.vertices, box.faces[:-1])  # what _clean sees as an open surface
    with pytest.raises(M.OpenSurfaceError):
        M._clean(np.asarray(pinched.vertices), np.asarray(pinched.faces), M.MeshConfig())

    fields = []
    real = M._marching_cubes

    def first_pinched(field, origin, voxel):
        fields.append(field)
        if len(fields) == 1:
            return np.asarray(pinched.vertices), np.asarray(pinched.faces)
        return real(field, origin, voxel)

    monkeypatch.setattr(M, "_marching_cubes", first_pinched)
    grid = M._Grid(np.zeros(3), 0.004, (14, 14, 14))
    occ = np.zeros(grid.shape, bool)
    occ[3:11, 3:11, 3:11] = True
    n = occ.size
    verts, faces = M._surface(grid, occ.ravel(), np.zeros(n, np.float32), np.zeros(n, bool), M.MeshConfig())
    assert len(fields) == 2 and not np.array_equal(fields[0], fields[1])  # the retry saw a smoothed field
    assert edges_watertight(faces) and len(verts) > 0


@pytest.fixture(scope="module")
def board_on_block():
    """A 30 x 6 x 2 cm board lying across a 5 x 10 x 6.8 cm block, seen once from the front and above:
    the block's top is under the board, the board's underside is hidden."""
    import trimesh

    block = Mesh(*(lambda m: (m.vertices, m.faces))(trimesh.creation.box([0.05, 0.10, 0.068])))
    board = Mesh(*(lambda m: (m.vertices, m.faces))(trimesh.creation.box([0.30, 0.06, 0.02])))
    poses = np.stack([make_pose(t=[0, 0, 0.034])[None], make_pose(t=[0, 0, 0.078])[None]])
    K = np.array([[300.0, 0, 128], [0, 300.0, 128], [0, 0, 1]])
    camera = Camera(K[None], look_at([0.0, -0.5, 0.38], [0, 0, 0.05])[None], 256, 256)
    return [block, board], poses, camera, _render([block, board], poses, camera)


def test_hidden_middle_of_a_block_under_a_board_holds_the_board_up(board_on_block):
    """What rests on an object hides its top; the space under it, within where the object was seen, is
    the object's (MeshConfig.resting_tol_voxels). Without it the block is its front face and a wedge."""
    meshes, poses, camera, seq = board_on_block
    masks = _masks(seq, 0)
    ious = {}
    for name, config in (("held", MeshConfig()), ("off", MeshConfig(resting_tol_voxels=-np.inf))):
        mesh, pose = reconstruct_mesh(seq, camera, masks, 0, support=Ground(), config=config)
        ious[name] = _compare(mesh, pose, meshes[0], poses[0, 0])[0]
    # the block reaches under the board, not behind it (it is 10 cm deep, the board 6 cm wide): IoU 0.64, was 0.20
    assert ious["held"] > 0.55 and ious["held"] > ious["off"] + 0.3, ious


def test_a_can_under_a_standing_tube_stays_solid_under_the_tubes_hollow():
    """A tube (open at both ends) standing on a can hides the can's top inside its walls, and no view sees
    it; held down under the tube's walls only, the revolution completion took the unseen middle for the
    inside of a cup and hollowed the can (suite 4d seed 10: 205 cm^3 of 470)."""
    import trimesh

    from ovow.synth.assets import _difference

    can = trimesh.creation.cylinder(radius=0.04, height=0.09, sections=64)
    outer = trimesh.creation.cylinder(radius=0.034, height=0.1, sections=64)
    inner = trimesh.creation.cylinder(radius=0.029, height=0.15, sections=64)
    tube = _difference(outer, inner)
    meshes = [Mesh(can.vertices, can.faces), Mesh(tube.vertices, tube.faces)]
    poses = np.stack([make_pose(t=[0, 0, 0.045])[None], make_pose(t=[0, 0, 0.14])[None]])
    K = np.array([[300.0, 0, 128], [0, 300.0, 128], [0, 0, 1]])
    camera = Camera(K[None], look_at([0.0, -0.42, 0.5], [0, 0, 0.07])[None], 256, 256)
    seq = _render(meshes, poses, camera)
    mesh, pose = reconstruct_mesh(seq, camera, _masks(seq, 0), 0, support=Ground())
    assert mesh.volume > 0.8 * meshes[0].volume, (mesh.volume, meshes[0].volume)
    assert _compare(mesh, pose, meshes[0], poses[0, 0])[0] > 0.75


def test_soft_template_is_only_as_thick_as_its_seen_side(board_on_block):
    """A soft object's template (MeshConfig.soft_template) is not filled down towards the table under it."""
    meshes, poses, camera, seq = board_on_block
    masks = _masks(seq, 1)
    heights = {}
    for soft in (False, True):
        mesh, pose = reconstruct_mesh(seq, camera, masks, 0, support=Ground(), config=MeshConfig(soft_template=soft))
        assert mesh.watertight
        heights[soft] = float(np.ptp(transform(mesh.vertices, pose)[:, 2]))
    # 2 cm thick: 2.6 cm as a soft template, 3.8 cm filled down like a rigid object
    assert heights[True] < 0.03 < heights[False], heights


def test_soft_template_of_a_ball_still_reaches_the_ground():
    """The seen-thickness rule leaves alone what stands on the support: a ball's contact patch is hidden
    below its lowest seen point, and the template is filled down to the ground there."""
    import trimesh

    ball = Mesh(*(lambda m: (m.vertices, m.faces))(trimesh.creation.icosphere(subdivisions=3, radius=0.05)))
    poses = make_pose(t=[0, 0, 0.05])[None, None]
    K = np.array([[300.0, 0, 96], [0, 300.0, 96], [0, 0, 1]])
    camera = Camera(K[None], look_at([0.0, -0.45, 0.32], [0, 0, 0.05])[None], 192, 192)
    seq = _render([ball], poses, camera)
    mesh, pose = reconstruct_mesh(seq, camera, _masks(seq, 0), 0, support=Ground(),
                                  config=MeshConfig(soft_template=True))
    assert transform(mesh.vertices, pose)[:, 2].min() < 0.005
    iou, _ = _compare(mesh, pose, ball, poses[0, 0])
    assert iou > 0.8, iou


def test_mask_pixels_along_another_instance_are_not_the_objects_surface():
    """A found mask strays over a contact by a few pixels. Those pixels of a can standing on a box,
    taken into the box's mask, raised the box's top; with the other instance's mask given
    (``others``) the ring along it is not fused and the box keeps its height."""
    import cv2
    import trimesh

    box = Mesh(*(lambda m: (m.vertices, m.faces))(trimesh.creation.box([0.12, 0.10, 0.06])))
    can = Mesh(*(lambda m: (m.vertices, m.faces))(trimesh.creation.cylinder(radius=0.03, height=0.08, sections=32)))
    poses = np.stack([make_pose(t=[0, 0, 0.03])[None], make_pose(t=[0, 0, 0.10])[None]])
    K = np.array([[300.0, 0, 128], [0, 300.0, 128], [0, 0, 1]])
    camera = Camera(K[None], look_at([0.0, -0.45, 0.30], [0, 0, 0.06])[None], 256, 256)
    seq = _render([box, can], poses, camera)
    box_mask, can_mask = _masks(seq, 0), _masks(seq, 1)
    grown = cv2.dilate(box_mask[0].astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    stray = box_mask | (grown & can_mask)  # 3 px of the can's pixels along the contact
    assert (stray & can_mask).sum() > 50
    tops = {}
    for name, others in (("trusted", None), ("ring", can_mask)):
        mesh, pose = reconstruct_mesh(seq, camera, stray, 0, support=Ground(), others=others)
        tops[name] = float(transform(mesh.vertices, pose)[:, 2].max())
    # 6 cm tall: 9.6 cm with the stray pixels trusted, 6.3 cm with the ring distrusted
    assert tops["trusted"] > 0.08 and abs(tops["ring"] - 0.06) < 0.005, tops
