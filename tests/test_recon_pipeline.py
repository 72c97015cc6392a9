"""End to end ``reconstruct``: accuracy on toy videos, motion classes, cache, CLI, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import ovow
from ovow.cli import main
from ovow.errors import InputError, ReconstructionError
from ovow.io.sequence import ArraySequence, Sequence
from ovow.recon.backends import get_backend, list_backends, parse_backend_options
from ovow.recon.geometry import render_rgbd
from ovow.recon.motion import MotionConfig, classify_motion, measure_motion
from ovow.recon.pipeline import ReconConfig, reconstruct
from ovow.scene import Camera, Ground, Mesh, Motion, invert_se3, make_pose, rotation_angle_deg
from ovow.synth.toy import look_at

SIZE = 112
K = np.array([[1.2 * SIZE, 0, (SIZE - 1) / 2], [0, 1.2 * SIZE, (SIZE - 1) / 2], [0, 0, 1.0]])


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("OVOW_CACHE", str(tmp_path / "cache"))


def _film(T: int, *, mover: bool = True, objects: bool = True):
    """A box sliding (and turning) past a still cylinder on a slab; returns (sequence, truth)."""
    box = trimesh.creation.box([0.08, 0.06, 0.07])
    cyl = trimesh.creation.cylinder(radius=0.035, height=0.1, sections=48)
    slab = trimesh.creation.box([1.6, 1.6, 0.02])
    poses_box = []
    for t in range(T):
        yaw = (0.4 if mover else 0.0) * t / max(T - 1, 1)
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        poses_box.append(make_pose(R, [-0.12 + (0.12 if mover else 0.0) * t / max(T - 1, 1), 0.0, 0.035]))
    truth = {"box": np.array(poses_box), "cyl": np.repeat(make_pose(t=[0.1, 0.1, 0.05])[None], T, 0)}
    meshes = [Mesh(box.vertices, box.faces), Mesh(cyl.vertices, cyl.faces)] if objects else []
    poses = [truth["box"], truth["cyl"]] if objects else []
    meshes.append(Mesh(slab.vertices, slab.faces))
    poses.append(np.repeat(make_pose(t=[0, 0, -0.01])[None], T, 0))
    camera = Camera.static(K, T, SIZE, SIZE, world_to_camera=look_at([0.0, -0.5, 0.5], [0.0, 0.0, 0.05]))
    colors = np.array([[200, 40, 40], [40, 40, 200], [150, 140, 120]][-len(meshes):], np.uint8)
    seq = render_rgbd(meshes, np.stack(poses), camera, colors=colors)
    masks = np.array([f.mask for f in seq])
    masks[masks == len(meshes)] = 0  # the slab is background
    colors_arr = np.array([f.color for f in seq])
    depths = np.array([f.depth for f in seq])
    return ArraySequence(colors_arr, depths, K=K, masks=masks), camera, truth


@pytest.fixture(scope="module")
def rigid_video():
    return _film(5)


def test_given_masks_end_to_end(rigid_video):
    seq, camera, truth = rigid_video
    scene = reconstruct(seq, assemble=False)
    assert len(scene.instances) == 2
    motions = {inst.label.split("_")[0]: inst.motion for inst in scene.instances}
    assert motions == {"red": Motion.RIGID, "blue": Motion.STATIC}
    assert all(inst.mesh.watertight for inst in scene.instances)
    recon = scene.meta["recon"]
    assert recon["camera"]["static"] and recon["segmentation"]["given_masks"]
    assert {"camera", "segment", "mesh", "track", "lighting", "total"} <= set(recon["timings"])
    # recon world = camera 0; the truth is in the toy world: compare the box's travel in camera-0 terms
    E0 = camera.world_to_camera[0]
    red = next(i.label for i in scene.instances if i.label.startswith("red"))
    want = truth["box"][:, :3, 3] @ E0[:3, :3].T + E0[:3, 3]
    # follow the true box centre of frame 0 with the recovered motion (independent of the mesh's origin)
    poses = scene.instance(red).poses
    rel = poses @ np.linalg.inv(poses[0])
    got = rel[:, :3, :3] @ want[0] + rel[:, :3, 3]
    # 112 px frames: the box is ~13 px wide, so 2 cm here (the 1 cm target is for 512 px, see benchmarks/)
    assert np.linalg.norm(got - want, axis=1).max() < 0.02
    R_rel = scene.instance(red).poses[-1, :3, :3] @ scene.instance(red).poses[0, :3, :3].T
    angle = np.degrees(np.arccos(np.clip((np.trace(R_rel) - 1) / 2, -1, 1)))
    # a box looks the same after a half turn, so tracking may land on either of the two (+180 deg) answers
    assert min(abs(angle - np.degrees(0.4)), abs(angle - (180 - np.degrees(0.4)))) < 5.0


def test_without_masks_and_assembled(rigid_video):
    seq, _, _ = rigid_video
    bare = ArraySequence(np.array([f.color for f in seq]), np.array([f.depth for f in seq]), K=K)
    scene = reconstruct(bare)
    assert len(scene.instances) == 2
    assert sorted(str(i.motion) for i in scene.instances) == ["rigid", "static"]
    assert not scene.meta["recon"]["segmentation"]["given_masks"]
    assert scene.ground.is_aligned and "assembly" in scene.meta
    for inst in scene.instances:  # resting on z = 0 after assembly
        assert abs(inst.world_vertices(0)[:, 2].min()) < 0.01


def test_cache_makes_the_second_run_free(rigid_video):
    seq, _, _ = rigid_video
    first = reconstruct(seq, assemble=False)
    second = reconstruct(seq, assemble=False)
    assert first.meta["recon"]["cache"] == "miss" and second.meta["recon"]["cache"] == "hit"
    assert second.labels == first.labels
    assert np.allclose(second.instances[0].poses, first.instances[0].poses)
    other = reconstruct(seq, ReconConfig(motion=MotionConfig(tau_translation=0.5)), assemble=False)
    assert other.meta["recon"]["cache"] == "miss"  # a different config is a different key
    assert all(i.motion == Motion.STATIC for i in other.instances)


def test_icp_repeats_bit_for_bit_single_threaded():
    # Open3D's TBB reductions sum in the order threads finish: the same ICP gave another pose run to
    # run (a sphere, whose spin is free, shows it at once), and a video's tracking grew that into cm
    import open3d as o3d

    from ovow.recon.threads import open3d_single_threaded

    sphere = trimesh.creation.icosphere(4, 0.05)
    rng = np.random.default_rng(0)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sphere.sample(20000, seed=1) + rng.normal(0, 1e-3, (20000, 3))))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sphere.sample(20000, seed=2)))
    tgt.estimate_normals()
    reg = o3d.pipelines.registration
    start = make_pose(t=[0.005, 0.003, 0.0])

    def icp():
        return reg.registration_icp(src, tgt, 0.01, start, reg.TransformationEstimationPointToPlane(),
                                    reg.ICPConvergenceCriteria(1e-9, 1e-9, 50)).transformation

    before = o3d.utility.get_max_threads()
    with open3d_single_threaded():
        first = icp()
        with open3d_single_threaded():  # nested or overlapping (reconstructions in threads): still one thread
            pass
        assert o3d.utility.get_max_threads() == 1
        assert all(np.array_equal(first, icp()) for _ in range(3))
    assert o3d.utility.get_max_threads() == before


def test_reconstruction_stages_run_open3d_single_threaded(rigid_video, monkeypatch):
    import open3d as o3d

    import ovow.recon.track as track

    seen = []
    real = track.track_instance
    monkeypatch.setattr(track, "track_instance", lambda *a, **k: seen.append(o3d.utility.get_max_threads()) or real(*a, **k))
    before = o3d.utility.get_max_threads()
    reconstruct(rigid_video[0], ReconConfig(cache=False))
    # the still cylinder, the sliding box, and the box again with its mesh of all views (retrack_rigid)
    assert seen == [1, 1, 1] and o3d.utility.get_max_threads() == before


def test_no_objects_is_an_empty_scene_said_clearly():
    seq, _, _ = _film(2, objects=False)
    bare = ArraySequence(np.array([f.color for f in seq]), np.array([f.depth for f in seq]), K=K)
    scene = reconstruct(bare)
    assert scene.instances == () and scene.n_frames == 2
    assert any("no objects found" in w for w in scene.meta["recon"]["warnings"])


def test_single_frame_input():
    seq, _, _ = _film(1)
    scene = reconstruct(seq, assemble=False)
    assert len(scene.instances) == 2 and scene.n_frames == 1
    assert all(i.motion == Motion.STATIC for i in scene.instances)


def test_object_leaving_the_frame():
    seq, _, _ = _film(4, mover=False)
    masks = np.array([f.mask for f in seq])
    depths = np.array([f.depth for f in seq])
    gone = masks[2:] == 1  # the box is out of view in the last two frames
    depths[2:][gone] = 0.0
    masks[2:][gone] = 0
    cut = ArraySequence(np.array([f.color for f in seq]), depths, K=K, masks=masks)
    scene = reconstruct(cut, assemble=False)
    assert len(scene.instances) == 2
    box = next(i for i in scene.instances if i.label.startswith("red"))
    assert np.isfinite(box.poses).all()
    assert scene.meta["recon"]["instances"][box.label]["frames_seen"] == 2


class _Frames(Sequence):
    """A sequence serving given frames as they are (NaNs, wrong sizes): what a buggy reader might do."""

    kind = "arrays"

    def __init__(self, colors, depths):
        super().__init__(n_frames=len(colors), width=colors[0].shape[1], height=colors[0].shape[0], fps=30.0, K=K,
                         source="test frames", has_depth=True, has_masks=False)
        self._c, self._d = colors, depths

    def _read(self, j):
        return self._c[j], self._d[j], None, j / 30.0


def test_nan_depth_is_treated_as_missing(rigid_video):
    seq, _, _ = rigid_video
    depths = [f.depth.copy() for f in seq]
    depths[1][:10] = np.nan
    scene = reconstruct(_Frames([f.color for f in seq], depths), assemble=False)
    assert len(scene.instances) == 2
    assert any("NaN" in w for w in scene.meta["recon"]["warnings"])


def test_mismatched_sizes_are_refused(rigid_video):
    seq, _, _ = rigid_video
    colors = [f.color for f in seq]
    depths = [f.depth for f in seq]
    depths[2] = depths[2][:-4]
    with pytest.raises(InputError, match="must both be"):
        reconstruct(_Frames(colors, depths), assemble=False)


def test_all_invalid_depth_is_refused():
    colors = np.zeros((2, 16, 16, 3), np.uint8)
    with pytest.raises(ReconstructionError, match="no frame has a valid depth"):
        reconstruct(ArraySequence(colors, np.zeros((2, 16, 16), np.float32), K=K))


def test_rgb_only_needs_a_depth_backend():
    colors = np.zeros((2, 16, 16, 3), np.uint8)
    with pytest.raises(ReconstructionError, match="depth backend"):
        reconstruct(ArraySequence(colors, K=K))


def test_cli_recon_writes_a_bundle_and_reports(tmp_path, capsys, rigid_video):
    from ovow.synth import SynthConfig, generate

    src = generate(tmp_path / "seq", SynthConfig(seed=4, n_frames=3, size=128, n_objects=2))
    out = tmp_path / "scene"
    assert main(["recon", str(src), "-o", str(out), "--no-assemble", "--frames", "0:2"]) == 0
    text = capsys.readouterr().out
    assert "total" in text and "s/frame" in text and "scene bundle" in text
    scene = ovow.load(out)
    assert scene.n_frames == 2 and len(scene.instances) >= 1
    # bad input: one line on stderr, exit 2, nothing written
    bad = tmp_path / "bad"
    assert main(["recon", str(tmp_path / "missing"), "-o", str(bad)]) == 2
    assert "error" in capsys.readouterr().err and not bad.exists()


def test_cli_backends_lists_every_stage(capsys):
    assert main(["backends"]) == 0
    text = capsys.readouterr().out
    for name in ("sam3", "foundationpose", "vggt", "hi3dgen", "motion324", "qwen3-vl", "geometric", "icp"):
        assert name in text
    assert "not installed" in text and "install:" in text


def test_backend_registry():
    rows = list_backends()
    stages = {r["stage"] for r in rows}
    assert {"camera", "segment", "mesh", "track", "label", "lighting", "depth"} <= stages
    assert all(r["installed"] for r in rows if r["default"])
    assert parse_backend_options(["segment=geometric"]) == {"segment": "geometric"}
    with pytest.raises(ReconstructionError, match="stage=name"):
        parse_backend_options(["segment"])
    with pytest.raises(ReconstructionError, match="choose one of"):
        parse_backend_options(["segment=magic"])
    with pytest.raises(ReconstructionError, match="not installed"):
        get_backend("segment", "sam3").load()


def test_motion_classes():
    T = 20
    rng = np.random.default_rng(0)
    still = np.repeat(np.eye(4)[None], T, 0)
    still[:, :3, 3] += rng.normal(0, 0.001, (T, 3))  # tracking noise
    rmse = np.full(T, 0.002)
    assert classify_motion(still, rmse) == Motion.STATIC
    moving = still.copy()
    moving[:, 0, 3] += np.linspace(0, 0.1, T)
    assert classify_motion(moving, rmse) == Motion.RIGID
    assert classify_motion(moving, np.full(T, 0.02)) == Motion.DEFORMABLE
    # a can spinning about its axis: the pose turns, the surface does not move
    can = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=64)
    spin = np.stack([make_pose(trimesh.transformations.rotation_matrix(0.05 * t, [0, 0, 1])[:3, :3]) for t in range(T)])
    assert classify_motion(spin, rmse) == Motion.RIGID
    assert classify_motion(spin, rmse, vertices=can.vertices) == Motion.STATIC
    box = trimesh.creation.box([0.1, 0.06, 0.05])
    assert classify_motion(spin, rmse, vertices=box.vertices) == Motion.RIGID
    # one failed registration does not make a still object a mover
    glitch = still.copy()
    glitch[7, :3, 3] += 0.2
    assert classify_motion(glitch, rmse) == Motion.STATIC
    ev = measure_motion(moving, rmse)
    assert ev.translation > 0.08 and ev.frames_used == T


def _turning_box(extents, poses: np.ndarray):
    """A red box at ``poses`` (T, 4, 4) on a slab, its true masks given; returns (sequence, camera, masks)."""
    T = len(poses)
    box = trimesh.creation.box(extents)
    slab = trimesh.creation.box([1.6, 1.6, 0.02])
    camera = Camera.static(K, T, SIZE, SIZE, world_to_camera=look_at([0.0, -0.45, 0.35], [0.0, 0.0, 0.03]))
    frames = render_rgbd([Mesh(box.vertices, box.faces), Mesh(slab.vertices, slab.faces)],
                         np.stack([poses, np.repeat(make_pose(t=[0, 0, -0.01])[None], T, 0)]), camera,
                         colors=np.array([[200, 40, 40], [150, 140, 120]], np.uint8))
    masks = np.array([f.mask == 1 for f in frames])
    seq = ArraySequence(np.array([f.color for f in frames]), np.array([f.depth for f in frames]), K=K,
                        masks=masks.astype(np.uint8))
    return seq, camera, masks


def test_a_mover_found_deformable_on_its_one_view_mesh_is_judged_on_the_mesh_of_all_views():
    """A turning rigid object's one-view mesh holds filled-in space on its unseen side (a dumbbell's, between
    its weights), which the camera sees through once it turns: that reads as a shape change. The mesh fused
    over all frames with the tracked poses fits every frame, and the object is rigid."""
    import manifold3d

    from ovow.recon.mesh import reconstruct_mesh
    from ovow.recon.pipeline import _build_instance
    from ovow.recon.segment import Track
    from ovow.recon.track import TrackResult

    T = 10
    poses = np.stack([make_pose(trimesh.transformations.rotation_matrix(np.radians(15.0 * t), [0, 0, 1])[:3, :3],
                                [0.0, 0.0, 0.03]) for t in range(T)])
    seq, camera, masks = _turning_box([0.1, 0.04, 0.06], poses)

    def mesh_fn(seq, camera, masks, anchor, *, poses_world=None, **kwargs):
        mesh, pose = reconstruct_mesh(seq, camera, masks, anchor, poses_world=poses_world, **kwargs)
        if poses_world is not None:
            return mesh, pose
        # the one-view mesh: a foot filled in behind it, 6 cm deep and 1.2 cm high, under the line of sight over
        # its top back edge (hidden at the anchor, seen through once the object turns)
        solid = manifold3d.Manifold(manifold3d.Mesh(mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32)))
        lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
        back = manifold3d.Manifold.cube([hi[0] - lo[0], 0.065, 0.012]).translate([lo[0], hi[1] - 0.005, lo[2]])
        out = (solid + back).to_mesh()
        return Mesh(np.asarray(out.vert_properties)[:, :3], np.asarray(out.tri_verts)), pose

    def track_fn(seq, camera, masks, mesh, anchor, pose_anchor, config=None):
        offset = invert_se3(poses[anchor]) @ pose_anchor  # the mesh frame in the true object frame
        return TrackResult(poses @ offset, np.ones(T), np.full(T, 0.001), [])

    track = Track("red_box_0", masks)
    fns = {"mesh": mesh_fn, "track": track_fn}
    inst, record = _build_instance(track, seq, camera, Ground(), fns, ReconConfig(), {})
    assert inst.motion == Motion.RIGID, record
    alone, _ = _build_instance(track, seq, camera, Ground(), fns, ReconConfig(refuse_rigid=False), {})
    assert alone.motion == Motion.DEFORMABLE  # what the one-view mesh says on its own


def test_a_rigid_mover_is_tracked_again_with_the_mesh_of_all_views():
    """The one-view mesh of a mug seen with its handle edge-on has the loop filled, and a registration
    spins it as the handle turns into profile (suite 4d seed 10); the mover is tracked again with the mesh
    fused over all frames with the first track's poses, and the scene keeps the second track's poses (here a
    fake track spins only the one-view mesh), unless the second track turns the object far more than the first
    (a flip and back)."""
    from ovow.recon.mesh import reconstruct_mesh
    from ovow.recon.pipeline import _build_instance
    from ovow.recon.segment import Track
    from ovow.recon.track import TrackResult

    T, anchor = 8, 0
    truth = np.stack([make_pose(trimesh.transformations.rotation_matrix(np.radians(6.0 * t), [0, 0, 1])[:3, :3],
                                [0.01 * t, 0.0, 0.03]) for t in range(T)])
    seq, camera, masks = _turning_box([0.08, 0.05, 0.06], truth)
    fused, flipped = [], []

    def mesh_fn(seq, camera, masks, anchor, *, poses_world=None, **kwargs):
        mesh, pose = reconstruct_mesh(seq, camera, masks, anchor, poses_world=poses_world, **kwargs)
        if poses_world is not None:
            fused.append(mesh)
        return mesh, pose

    def track_fn(seq, camera, masks, mesh, anchor, pose_anchor, config=None):
        poses = truth @ (invert_se3(truth[anchor]) @ pose_anchor)
        if any(mesh is m for m in fused):  # told apart in the record by its fit
            if flipped:  # frames 1-3 turned a half turn: 360 deg more turning than the first track
                poses[1:4] = poses[1:4] @ make_pose(trimesh.transformations.rotation_matrix(np.pi, [0, 0, 1])[:3, :3])
            return TrackResult(poses, np.full(T, 0.9), np.full(T, 0.002), [3])
        # the one-view mesh: spun off by 30 deg from frame 4 on
        spin = make_pose(trimesh.transformations.rotation_matrix(np.radians(30.0), [0, 0, 1])[:3, :3])
        poses[4:] = poses[4:] @ spin
        return TrackResult(poses, np.ones(T), np.full(T, 0.001), [])

    track = Track("red_box_0", masks, anchor_frame=anchor)
    fns = {"mesh": mesh_fn, "track": track_fn}

    def spun_deg(inst) -> float:
        rel = [inst.poses[t] @ invert_se3(inst.poses[anchor]) @ truth[anchor] @ invert_se3(truth[t]) for t in range(T)]
        return max(rotation_angle_deg(r[:3, :3]) for r in rel)

    inst, record = _build_instance(track, seq, camera, Ground(), fns, ReconConfig(), {})
    assert inst.motion == Motion.RIGID, record
    assert spun_deg(inst) < 0.1
    # the record describes the track kept, not the first one
    assert (record["median_fitness"], record["reregistered"], record["rmse_m"]) == pytest.approx((0.9, 1, 0.002))
    assert record["rotation_deg"] == pytest.approx(measure_motion(inst.poses, np.zeros(T)).rotation_deg)
    once, record = _build_instance(track, seq, camera, Ground(), fns, ReconConfig(retrack_rigid=False), {})
    assert spun_deg(once) == pytest.approx(30.0, abs=0.1)  # the first track's poses, kept before
    assert (record["median_fitness"], record["reregistered"], record["rmse_m"]) == pytest.approx((1.0, 0, 0.001))
    flipped.append(True)
    kept, record = _build_instance(track, seq, camera, Ground(), fns, ReconConfig(), {})
    assert spun_deg(kept) == pytest.approx(30.0, abs=0.1)  # the first track's poses, not the flip
    assert (record["median_fitness"], record["reregistered"]) == pytest.approx((1.0, 0))


def test_a_spin_about_an_axis_of_symmetry_is_no_turn():
    # a can spun by ICP about its axis turns nothing that shows; a tilt does
    from ovow.recon.pipeline import _turned_deg

    spin = np.stack([make_pose(trimesh.transformations.rotation_matrix(np.radians(30.0 * t), [0, 0, 1])[:3, :3])
                     for t in range(5)])
    assert _turned_deg(spin, None) == pytest.approx(120.0)
    assert _turned_deg(spin, np.array([0.0, 0.0, 1.0])) == pytest.approx(0.0, abs=1e-6)
    tilt = np.stack([make_pose(trimesh.transformations.rotation_matrix(np.radians(30.0 * t), [1, 0, 0])[:3, :3])
                     for t in range(5)])
    assert _turned_deg(tilt, np.array([0.0, 0.0, 1.0])) == pytest.approx(120.0, abs=1e-6)
