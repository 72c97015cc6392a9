"""ovow.synth: the renderer agrees with the ground truth it writes, scenes are physical and deterministic."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import ovow
from ovow.errors import InputError, OvowError
from ovow.synth import SynthConfig, compose, generate, render, toy_scene
from ovow.synth.assets import SHAPES, SIZE_RANGE, library_asset
from ovow.synth.sim import HullDistance

TINY = {"n_frames": 6, "size": 160}


def _read(seq_dir, t):
    import cv2

    name = f"{t:06d}.png"
    rgb = cv2.imread(str(seq_dir / "rgb" / name))[:, :, ::-1]
    depth = cv2.imread(str(seq_dir / "depth" / name), cv2.IMREAD_UNCHANGED)
    mask = cv2.imread(str(seq_dir / "masks" / name), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16
    return rgb, depth.astype(np.float64) * 0.001, mask.astype(np.int64)


def _raycast(scene, t, K):
    """Expected instance ids (H, W) and the object-only raycasting scene at frame t (Open3D)."""
    import open3d as o3d

    objects = o3d.t.geometry.RaycastingScene()
    for k, inst in enumerate(scene.instances):
        gid = objects.add_triangles(inst.world_vertices(t).astype(np.float32), inst.mesh.faces.astype(np.uint32))
        assert gid == k
    H, W = scene.camera.height, scene.camera.width
    v, u = np.mgrid[0:H, 0:W]
    pix = np.stack([u.ravel(), v.ravel(), np.ones(H * W)], axis=1)
    cam_to_world = scene.camera.camera_to_world(t)
    dirs = (pix @ np.linalg.inv(K).T) @ cam_to_world[:3, :3].T
    rays = np.concatenate([np.broadcast_to(cam_to_world[:3, 3], dirs.shape), dirs], axis=1).astype(np.float32)
    hit = objects.cast_rays(o3d.core.Tensor(rays))
    ids = hit["geometry_ids"].numpy().astype(np.int64)
    expected = np.where(np.isfinite(hit["t_hit"].numpy()), ids + 1, 0).reshape(H, W)
    return expected, objects, pix, cam_to_world


def _check_consistency(seq_dir, frames):
    """Depth back-projects onto the GT meshes (< 1 mm median), masks match the GT silhouettes (IoU > 0.9)."""
    import open3d as o3d

    scene = ovow.load(seq_dir / "gt")
    K = np.loadtxt(seq_dir / "cam_K.txt")
    np.testing.assert_allclose(K, scene.camera.K[0])
    meta = json.loads((seq_dir / "meta.json").read_text())
    assert meta["fps"] == 30 and meta["depth_scale"] == 0.001
    assert meta["instances"] == {str(k + 1): inst.label for k, inst in enumerate(scene.instances)}
    for t in frames:
        rgb, depth, mask = _read(seq_dir, t)
        expected, objects, pix, cam_to_world = _raycast(scene, t, K)
        # back-project through K and camera_to_world: x_w = R (z K^-1 [u v 1]) + c
        pts = (pix @ np.linalg.inv(K).T) * depth.reshape(-1, 1)
        world = pts @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]
        on_object = (mask.ravel() > 0) & (depth.ravel() > 0)
        assert on_object.sum() > 200
        dist = objects.compute_distance(o3d.core.Tensor(world[on_object].astype(np.float32))).numpy()
        assert np.median(dist) < 1e-3, f"frame {t}: depth is {np.median(dist) * 1000:.2f} mm off the GT meshes"
        ground = (mask.ravel() == 0) & (depth.ravel() > 0)
        assert np.median(np.abs(world[ground, 2])) < 1e-3, "ground pixels do not back-project onto z = 0"
        for k in range(1, len(scene.instances) + 1):
            want, got = expected == k, mask == k
            if want.sum() < 40:  # (nearly) hidden at this frame
                continue
            iou = (want & got).sum() / (want | got).sum()
            assert iou > 0.9, f"frame {t}: mask of {scene.instances[k - 1].label} has IoU {iou:.3f} with the GT"
        assert rgb.std() > 10  # colour carries information (texture, shading)
    return scene


def test_library_has_twelve_watertight_shapes_with_concavities():
    rng = np.random.default_rng(0)
    concave = 0
    assert len(SHAPES) >= 12
    for noun in SHAPES:
        asset = library_asset(noun, rng)
        mesh = asset.mesh
        assert mesh.is_watertight and mesh.volume > 0, noun
        extent = np.ptp(mesh.bounds, axis=0)
        assert SIZE_RANGE[0] <= extent.max() <= SIZE_RANGE[1], noun
        np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0, atol=1e-9)
        concave += mesh.volume < 0.7 * mesh.convex_hull.volume
    assert concave >= 6  # mug, bowl, tray, tube, vase, bracket, torus, dumbbell


@pytest.mark.parametrize(
    "motion, extra",
    [("static", {"layout": "touching"}), ("rigid", {"camera": "arc"}), ("deformable", {"deformable": "ball", "n_frames": 10})],
)
def test_render_matches_ground_truth(tmp_path, motion, extra):
    config = SynthConfig(**{**TINY, **extra}, seed=5, motion=motion)
    out = generate(tmp_path / "seq", config)
    scene = _check_consistency(out, frames=[0, config.n_frames // 2, config.n_frames - 1])
    assert scene.n_frames == config.n_frames
    assert sum(str(i.motion) == motion for i in scene.instances) >= 1
    assert scene.validate() == []


def test_render_films_any_scene(tmp_path):
    import dataclasses

    scene = toy_scene(n_frames=3, motion="rigid", n_objects=3, seed=1, size=120)
    _check_consistency(render(scene, tmp_path / "toy"), frames=[0, 2])
    K = scene.camera.K.copy()
    K[:, 0, 2] += 3.0
    off_centre = scene.replace(camera=dataclasses.replace(scene.camera, K=K))
    with pytest.raises(OvowError, match="principal point"):
        render(off_centre, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_same_seed_same_bytes(tmp_path):
    config = SynthConfig(seed=11, motion="rigid", n_frames=4, size=96)
    a, b = generate(tmp_path / "a", config), generate(tmp_path / "b", config)
    for sub in ("rgb", "depth", "masks"):
        for file in sorted((a / sub).iterdir()):
            assert file.read_bytes() == (b / sub / file.name).read_bytes(), f"{sub}/{file.name} differs"
    ga, gb = ovow.load(a / "gt"), ovow.load(b / "gt")
    assert ga.labels == gb.labels
    for x, y in zip(ga.instances, gb.instances):
        np.testing.assert_array_equal(x.poses, y.poses)
        np.testing.assert_array_equal(x.mesh.vertices, y.mesh.vertices)
    np.testing.assert_array_equal(ga.camera.world_to_camera, gb.camera.world_to_camera)
    other = compose(SynthConfig(seed=12, motion="rigid", n_frames=4, size=96))
    assert other.labels != ga.labels or not np.array_equal(other.instances[0].poses, ga.instances[0].poses)


def _hull_distances(scene, t):
    import trimesh

    hulls = HullDistance([trimesh.Trimesh(i.mesh.vertices, i.mesh.faces, process=False) for i in scene.instances])
    hulls.set_poses({k: inst.poses[t] for k, inst in enumerate(scene.instances)})
    n = len(scene.instances)
    return np.array([[hulls.distance(i, j) if i != j else np.inf for j in range(n)] for i in range(n)])


def _least_visible(scene, t=0):
    """Smallest fraction of an instance's own silhouette left visible among the others (1 = none hidden)."""
    import open3d as o3d

    K = scene.camera.K[t]
    expected, _, pix, cam_to_world = _raycast(scene, t, K)
    dirs = (pix @ np.linalg.inv(K).T) @ cam_to_world[:3, :3].T
    rays = o3d.core.Tensor(np.concatenate([np.broadcast_to(cam_to_world[:3, 3], dirs.shape), dirs], axis=1).astype(np.float32))
    fractions = []
    for k, inst in enumerate(scene.instances):
        alone = o3d.t.geometry.RaycastingScene()
        alone.add_triangles(inst.world_vertices(t).astype(np.float32), inst.mesh.faces.astype(np.uint32))
        own = np.isfinite(alone.cast_rays(rays)["t_hit"].numpy()).sum()
        fractions.append((expected.ravel() == k + 1).sum() / max(own, 1))
    return min(fractions)


@pytest.mark.parametrize("layout", ["spread", "touching", "stacked", "clutter"])
def test_layouts_rest_without_overlap(layout):
    scene = compose(SynthConfig(seed=2, layout=layout, n_frames=2, n_objects=4, size=128))
    assert _least_visible(scene) < 0.97, f"{layout}: no object is partially occluded"
    d = _hull_distances(scene, 0)
    assert d.min() > -1e-3, f"{layout}: objects overlap by {-d.min() * 1000:.2f} mm"
    lows = [inst.world_vertices(0)[:, 2].min() for inst in scene.instances]
    support = dict(scene.meta["support"])
    for inst, low in zip(scene.instances, lows):
        if inst.label in support:  # resting on its base's flat top
            base = scene.instance(support[inst.label])
            assert abs(low - base.world_vertices(0)[:, 2].max()) < 2e-3
        else:
            assert abs(low) < 2e-3, f"{inst.label} is not resting on the ground (lowest point {low * 1000:.1f} mm)"
    if layout == "spread":
        assert d.min() > 0.02
    if layout == "touching":
        assert (d.min(axis=1) < 0.0055).all()
    if layout == "stacked":
        assert len(support) == 1


def test_rigid_movers_slide_on_the_ground_without_collisions():
    scene = compose(SynthConfig(seed=4, motion="rigid", n_frames=24, n_movers=2, n_objects=4))
    movers = [i for i in scene.instances if str(i.motion) == "rigid"]
    assert len(movers) == 2 and set(scene.meta["trajectories"]) == {m.label for m in movers}
    for m in movers:
        p = m.poses
        np.testing.assert_allclose(p[:, 2, 3], p[0, 2, 3], atol=1e-12)  # height kept
        turn = p[:, :3, :3] @ p[0, :3, :3].T
        np.testing.assert_allclose(turn[:, 2], np.broadcast_to([0.0, 0.0, 1.0], (len(p), 3)), atol=1e-9)  # about Z only
        assert np.linalg.norm(p[-1, :2, 3] - p[0, :2, 3]) > 0.01
    start = _hull_distances(scene, 0)
    for t in (6, 12, 23):
        assert (_hull_distances(scene, t) > np.minimum(start, 0) - 2e-4).all()


@pytest.mark.parametrize("kind", ["ball", "slab", "sponge"])
def test_deformable_surface_keeps_topology_and_deforms(kind):
    scene = compose(SynthConfig(seed=1, motion="deformable", deformable=kind, n_frames=30, n_objects=3))
    soft = scene.instance(scene.meta["deformable"]["label"])
    assert str(soft.motion) == "deformable" and soft.mesh.watertight and soft.mesh.volume > 0
    assert soft.vertices.shape == (30, len(soft.mesh.vertices), 3)
    # non-rigid change: pairwise distances between vertices change by more than a centimetre
    if kind == "slab":
        # a bend keeps distances along the slab: measure what no rigid motion of frame 0 explains
        from ovow.recon.geometry import kabsch

        fits = [kabsch(soft.vertices[0], v) for v in soft.vertices]
        off = [np.linalg.norm(soft.vertices[0] @ T[:3, :3].T + T[:3, 3] - v, axis=1).max() for T, v in zip(fits, soft.vertices)]
        assert max(off) > 0.005
    else:
        # the ball's bar goes back; the sponge stays pushed
        first, last = soft.vertices[0], soft.vertices[-1] if kind == "sponge" else soft.vertices[15]
        idx = np.random.default_rng(0).integers(0, len(first), (200, 2))
        change = np.abs(np.linalg.norm(first[idx[:, 0]] - first[idx[:, 1]], axis=1) - np.linalg.norm(last[idx[:, 0]] - last[idx[:, 1]], axis=1))
        assert change.max() > 0.01
    assert soft.world_vertices(29)[:, 2].min() > -2e-3  # does not sink into the ground
    assert len(scene.instances) == 3


def test_user_asset_folder(tmp_path):
    import trimesh

    folder = tmp_path / "assets"
    folder.mkdir()
    trimesh.creation.capsule(height=0.5, radius=0.2).export(folder / "pill_1.stl")
    trimesh.creation.annulus(r_min=0.1, r_max=0.3, height=0.2).export(folder / "Washer.obj")
    scene = compose(SynthConfig(seed=0, assets=str(folder), n_objects=3, n_frames=2))
    assert {i.label.rsplit("_", 1)[0] for i in scene.instances} <= {"pill", "washer"}
    assert all(0.04 <= np.ptp(i.mesh.vertices, axis=0).max() <= 0.4 for i in scene.instances)
    (folder / "open.stl").write_bytes(trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]).export(file_type="stl"))
    with pytest.raises(InputError, match="open.stl: not watertight"):
        compose(SynthConfig(seed=0, assets=str(folder), n_frames=2))


def test_bad_settings_are_refused():
    with pytest.raises(InputError, match="motion must be one of"):
        SynthConfig(motion="wobbly")
    with pytest.raises(InputError, match="n_objects"):
        SynthConfig(n_objects=(0, 3))


def test_cli_writes_a_sequence_inspect_reads(tmp_path):
    out = tmp_path / "seq"
    run = [sys.executable, "-m", "ovow.cli"]
    done = subprocess.run([*run, "synth", "-o", str(out), "--seed", "3", "--motion", "rigid", "--frames", "3", "--size", "64"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "mask ids: 1=" in done.stdout
    shown = subprocess.run([*run, "inspect", str(out / "gt")], capture_output=True, text=True)
    assert shown.returncode == 0 and "rigid" in shown.stdout
    seq = ovow.open_sequence(out)
    assert len(seq) == 3 and seq.has_depth and seq.has_masks
    np.testing.assert_allclose(seq.K, ovow.load(out / "gt").camera.K[0])
    bad = subprocess.run([*run, "synth", "-o", str(tmp_path / "bad"), "--objects", "x"], capture_output=True, text=True)
    assert bad.returncode == 2 and "range like 3-5" in bad.stderr
    assert not (tmp_path / "bad").exists()
