"""Pose tracking: ICP frame to frame, global re-registration on a jump, unseen frames, static locking."""

from __future__ import annotations

import numpy as np
import pytest

from ovow.errors import InputError
from ovow.recon.geometry import render_rgbd
from ovow.recon.track import TrackConfig, TrackResult, lock_static, track_instance
from ovow.scene import Camera, Mesh, invert_se3, make_pose
from ovow.synth.toy import look_at


def _box() -> Mesh:
    import trimesh

    box = trimesh.creation.box([0.12, 0.07, 0.05])  # no rotational symmetry about z but 180 deg
    return Mesh(box.vertices, box.faces)


def _yaw(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _scene(T: int, jump_at: int | None = None, hidden: tuple[int, ...] = (), moving_camera: bool = False):
    """A box sliding and turning on a table, seen by a 160 px camera; returns (seq, camera, masks, mesh, poses)."""
    import trimesh

    mesh = _box()
    poses = np.stack([make_pose(_yaw(0.4 * t / T), [0.08 * t / T, 0.03 * t / T, 0.025]) for t in range(T)])
    if jump_at is not None:
        poses[jump_at:] = make_pose(_yaw(0.6), [-0.08, 0.06, 0.0]) @ poses[jump_at:]
    slab = trimesh.creation.box([3.0, 3.0, 0.02])
    slab.apply_translation([0, 0, -0.01])
    K = np.array([[190.0, 0, 79.5], [0, 190.0, 79.5], [0, 0, 1]])
    eyes = [[0.1 * np.sin(0.5 * t / T) if moving_camera else 0.0, -0.45, 0.5] for t in range(T)]
    E = np.stack([look_at(e, [0, 0, 0]) for e in eyes])
    camera = Camera(np.repeat(K[None], T, 0), E, 160, 160)
    seq = render_rgbd([mesh, Mesh(slab.vertices, slab.faces)],
                      np.stack([poses, np.repeat(np.eye(4)[None], T, 0)]), camera)
    masks = np.stack([f.mask == 1 for f in seq])
    masks[list(hidden)] = False
    return seq, camera, masks, mesh, poses


def _errors(result: TrackResult, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame translation (m) and rotation (deg) errors."""
    t_err = np.linalg.norm(result.poses[:, :3, 3] - poses[:, :3, 3], axis=1)
    R = np.einsum("tji,tjk->tik", result.poses[:, :3, :3], poses[:, :3, :3])
    r_err = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return t_err, r_err


def _perturbed(pose: np.ndarray) -> np.ndarray:
    """The anchor pose a mesh stage would give: a few mm and a degree off."""
    return make_pose(_yaw(np.radians(1.0)), [0.003, -0.002, 0.001]) @ pose


@pytest.mark.parametrize("moving_camera", [False, True])
def test_tracks_a_sliding_turning_box(moving_camera):
    seq, camera, masks, mesh, poses = _scene(16, moving_camera=moving_camera)
    anchor = 8
    result = track_instance(seq, camera, masks, mesh, anchor, poses[anchor])
    assert result.poses.shape == (16, 4, 4) and result.fitness.shape == (16,) and result.rmse.shape == (16,)
    t_err, r_err = _errors(result, poses)
    assert np.median(t_err) < 0.002 and t_err.max() < 0.01, t_err
    assert np.median(r_err) < 1.0 and r_err.max() < 3.0, r_err
    assert (result.fitness > 0.9).all() and (result.rmse < 0.003).all()
    assert result.reregistered == []
    # world poses are proper rigid transforms
    R = result.poses[:, :3, :3]
    assert np.allclose(np.einsum("tji,tjk->tik", R, R), np.eye(3), atol=1e-9)


def test_recovers_from_an_inexact_anchor_pose():
    seq, camera, masks, mesh, poses = _scene(8)
    result = track_instance(seq, camera, masks, mesh, 0, _perturbed(poses[0]))
    t_err, r_err = _errors(result, poses)
    # the anchor keeps the given pose; every other frame is registered to the depth
    assert t_err[1:].max() < 0.003 and r_err[1:].max() < 1.0, (t_err, r_err)


def test_jump_triggers_global_reregistration():
    seq, camera, masks, mesh, poses = _scene(12, jump_at=6)
    result = track_instance(seq, camera, masks, mesh, 0, poses[0])
    assert 6 in result.reregistered
    t_err, r_err = _errors(result, poses)
    # a box is symmetric under a half turn: compare to the nearer of the two equivalent poses
    flipped = poses @ make_pose(_yaw(np.pi))
    t_alt, r_alt = _errors(result, flipped)
    r_best = np.minimum(r_err, r_alt)
    assert np.median(t_err[6:]) < 0.005 and np.median(r_best[6:]) < 3.0, (t_err, r_err, r_alt)
    # and without the fallback, ICP alone loses the box
    lost = track_instance(seq, camera, masks, mesh, 0, poses[0], config=TrackConfig(min_fitness=0.0, max_rmse=np.inf))
    assert lost.reregistered == []
    assert np.median(_errors(lost, poses)[0][6:]) > 0.02


def test_unseen_frames_hold_the_last_pose():
    seq, camera, masks, mesh, poses = _scene(10, hidden=(6, 7))
    result = track_instance(seq, camera, masks, mesh, 2, poses[2])
    assert result.fitness[6] == 0 and result.fitness[7] == 0 and np.isinf(result.rmse[6])
    assert np.allclose(result.poses[6], result.poses[5]) and np.allclose(result.poses[7], result.poses[5])
    t_err, _ = _errors(result, poses)
    assert t_err[8:].max() < 0.005  # picked up again when it reappears


def test_world_pose_follows_camera_motion():
    """eq. 9: with a moving camera, T_w = inv(E_t) @ T_cam keeps a static object still in world."""
    seq, camera, masks, mesh, _ = _scene(6, moving_camera=True)
    still = np.repeat(make_pose(t=[0, 0, 0.025])[None], 6, 0)
    import trimesh

    slab = trimesh.creation.box([3.0, 3.0, 0.02])
    slab.apply_translation([0, 0, -0.01])
    seq = render_rgbd([mesh, Mesh(slab.vertices, slab.faces)], np.stack([still, np.repeat(np.eye(4)[None], 6, 0)]),
                      camera)
    masks = np.stack([f.mask == 1 for f in seq])
    result = track_instance(seq, camera, masks, mesh, 0, still[0])
    assert np.abs(result.poses - still).max() < 0.003


def test_single_frame_input():
    seq, camera, masks, mesh, poses = _scene(1)
    result = track_instance(seq, camera, masks, mesh, 0, poses[0])
    assert result.poses.shape == (1, 4, 4) and np.allclose(result.poses[0], poses[0])
    assert result.fitness[0] > 0.9 and result.reregistered == []


def test_lock_static_repeats_the_anchor_pose():
    poses = np.stack([make_pose(_yaw(0.1 * t), [t, 0, 0]) for t in range(5)])
    locked = lock_static(poses, 3)
    assert locked.shape == (5, 4, 4) and np.array_equal(locked, np.repeat(poses[3][None], 5, 0))
    assert np.allclose(invert_se3(locked[0]) @ poses[3], np.eye(4))


def test_bad_inputs():
    seq, camera, masks, mesh, poses = _scene(3)
    with pytest.raises(InputError, match="masks must be"):
        track_instance(seq, camera, masks[:2], mesh, 0, poses[0])
    with pytest.raises(InputError, match="anchor"):
        track_instance(seq, camera, masks, mesh, 7, poses[0])


def _filmed_on_a_table(mesh: Mesh, poses: np.ndarray, eye) -> tuple:
    """``mesh`` at ``poses`` (T, 4, 4) on a table, filmed by a still 160 px camera at ``eye`` looking at the
    origin; returns (seq, camera, masks)."""
    import trimesh

    T = len(poses)
    table = trimesh.creation.box([3.0, 3.0, 0.02])
    table.apply_translation([0, 0, -0.01])
    K = np.array([[190.0, 0, 79.5], [0, 190.0, 79.5], [0, 0, 1]])
    camera = Camera(np.repeat(K[None], T, 0), np.repeat(look_at(eye, [0, 0, 0])[None], T, 0), 160, 160)
    seq = render_rgbd([mesh, Mesh(table.vertices, table.faces)], np.stack([poses, np.repeat(np.eye(4)[None], T, 0)]),
                      camera)
    return seq, camera, np.stack([f.mask == 1 for f in seq])


def _flat_scene(T: int, silhouette_weight: float):
    """A thin slab turning in place, seen from almost straight above: its depth is one plane, so
    only the outline of its mask shows the turn. Returns (rotation errors (deg), result)."""
    import trimesh

    slab = trimesh.creation.box([0.14, 0.08, 0.012])
    mesh = Mesh(slab.vertices, slab.faces)
    poses = np.stack([make_pose(_yaw(0.5 * t / T), [0.0, 0.0, 0.006]) for t in range(T)])
    seq, camera, masks = _filmed_on_a_table(mesh, poses, [0.0, -0.03, 0.45])
    result = track_instance(seq, camera, masks, mesh, 0, poses[0], config=TrackConfig(silhouette_weight=silhouette_weight))
    return _errors(result, poses)[1], result


def test_mask_outline_sees_a_flat_object_turn():
    r_err, result = _flat_scene(10, TrackConfig().silhouette_weight)
    assert r_err.max() < 1.5, r_err
    assert (result.fitness > 0.9).all()
    # depth alone cannot see the turn: the pose keeps the prediction and falls behind
    r_blind, _ = _flat_scene(10, 0.0)
    assert r_blind.max() > 10.0, r_blind


def test_ransac_recovers_a_transform_through_outliers_and_is_repeatable():
    from ovow.recon.track import _ransac_rigid

    rng = np.random.default_rng(3)
    P = rng.uniform(-0.1, 0.1, (200, 3))
    truth = make_pose(_yaw(1.1) @ np.array([[1, 0, 0], [0, 0.6, -0.8], [0, 0.8, 0.6]]), [0.3, -0.2, 0.5])
    Q = P @ truth[:3, :3].T + truth[:3, 3] + rng.normal(0, 1e-4, P.shape)
    wrong = rng.random(200) < 0.6  # 60 % false matches
    Q[wrong] = rng.uniform(-0.1, 0.1, (wrong.sum(), 3))
    found = _ransac_rigid(P, Q, 0.002, 50000, seed=0)
    assert np.abs(found - truth).max() < 1e-3
    assert np.array_equal(found, _ransac_rigid(P, Q, 0.002, 50000, seed=0))
    assert _ransac_rigid(P[:2], Q[:2], 0.002, 100, seed=0) is None


def test_global_registration_is_repeatable():
    """Open3D's multi-threaded RANSAC returned different poses for the same frame; ours may not."""
    from ovow.recon.track import _Registrar

    seq, camera, masks, mesh, poses = _scene(8, jump_at=4)
    reg = _Registrar(mesh, TrackConfig())
    obs = reg.observe(seq, camera, masks, 5)
    first = reg.global_registration(obs)
    assert first is not None
    for _ in range(3):
        assert np.array_equal(reg.global_registration(obs), first)
    T_cam, fitness, _ = reg.icp(obs, first)
    assert fitness > 0.9
    truth = camera.world_to_camera[5] @ poses[5]
    # the box's centre is its origin, so the position is right whichever symmetric turn was found
    assert np.linalg.norm(T_cam[:3, 3] - truth[:3, 3]) < 0.005


def test_outline_distances_are_exact_and_repeat_bit_for_bit():
    """OpenCV's precise distance transform gave the same mask distances differing in the last bit from call
    to call, and a track grew that into a centimetre; the outline term's distances must repeat exactly."""
    from scipy.spatial import cKDTree

    from ovow.recon.track import _Registrar

    seq, camera, masks, mesh, _ = _scene(4)
    reg = _Registrar(mesh, TrackConfig())
    maps = [reg._outline_maps(reg.observe(seq, camera, masks, 2)) for _ in range(200)]
    for other in maps[1:]:
        assert all(np.array_equal(a, b) for a, b in zip(maps[0], other))
    lo, sdf = maps[0][:2]
    # the signed distance to the nearest pixel across the outline (> 0 outside the mask), brute force
    m = masks[2][lo[0]:lo[0] + sdf.shape[0], lo[1]:lo[1] + sdf.shape[1]]
    grid = np.indices(m.shape).reshape(2, -1).T
    inside, outside = grid[m.ravel()], grid[~m.ravel()]
    want = np.where(m.ravel(), -cKDTree(outside).query(grid)[0], cKDTree(inside).query(grid)[0])
    assert np.abs(sdf.ravel() - want).max() < 1e-5
    # a frame's refinements (the candidate poses of a re-registration) share its maps
    obs = reg.observe(seq, camera, masks, 1)
    assert reg._outline_maps(obs) is reg._outline_maps(obs)


def _striped(points: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: eight red / white stripes around the z axis (a mug's pattern, no handle)."""
    stripe = (np.floor(np.arctan2(points[:, 1], points[:, 0]) / (np.pi / 4)) % 2).astype(bool)
    return np.where(stripe[:, None], [220, 220, 220], [200, 40, 40]).astype(np.uint8)


def _spinning_cylinder(T: int, min_texture: float):
    """A striped cylinder spinning about its own axis in place: to geometry every frame looks the
    same, only the texture shows the turn. Returns the rotation errors (deg) per frame."""
    import trimesh

    from ovow.io.sequence import ArraySequence
    from ovow.recon.geometry import transform

    cyl = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=96)
    mesh = Mesh(cyl.vertices, cyl.faces, vertex_colors=np.concatenate(
        [_striped(cyl.vertices), np.full((len(cyl.vertices), 1), 255, np.uint8)], axis=1))
    poses = np.stack([make_pose(_yaw(np.radians(1.5 * t)), [0.0, 0.0, 0.05]) for t in range(T)])
    table = trimesh.creation.box([3.0, 3.0, 0.02])
    table.apply_translation([0, 0, -0.01])
    K = np.array([[190.0, 0, 79.5], [0, 190.0, 79.5], [0, 0, 1]])
    camera = Camera(np.repeat(K[None], T, 0), np.repeat(look_at([0.0, -0.35, 0.25], [0, 0, 0.05])[None], T, 0), 160, 160)
    seq = render_rgbd([mesh, Mesh(table.vertices, table.faces)], np.stack([poses, np.repeat(np.eye(4)[None], T, 0)]),
                      camera)
    rgb = np.stack([f.color for f in seq])
    for t, frame in enumerate(seq):  # paint the stripes where the cylinder is seen
        rows, cols = np.nonzero(frame.mask == 1)
        z = frame.depth[rows, cols]
        cam = np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], axis=1)
        obj = transform(cam, invert_se3(camera.world_to_camera[t] @ poses[t]))
        rgb[t, rows, cols] = _striped(obj)
    seq = ArraySequence(rgb, np.stack([f.depth for f in seq]), K=K, masks=np.stack([f.mask for f in seq]))
    masks = np.stack([f.mask == 1 for f in seq])
    result = track_instance(seq, camera, masks, mesh, 0, poses[0], config=TrackConfig(min_texture=min_texture))
    return _errors(result, poses)[1]


def test_colour_sees_the_spin_geometry_cannot():
    r_err = _spinning_cylinder(12, TrackConfig().min_texture)
    assert np.median(r_err) < 2.0 and r_err.max() < 4.0, r_err
    # without colour the spin is blind to ICP: the pose keeps its prediction and falls behind
    r_blind = _spinning_cylinder(12, 2.0)
    assert r_blind.max() > 10.0, r_blind


def test_a_still_object_keeps_its_pose_without_registering_and_a_slow_slide_is_still_followed(monkeypatch):
    # a box standing still for 10 frames, then sliding 0.4 mm a frame: each frame changes less than
    # still_depth_tol from the one before, but the hold compares with the last registered frame, so the
    # slide is registered once it adds up, and followed as closely as registering every frame does
    import ovow.recon.track as track

    mesh = _box()
    poses = np.stack([make_pose(t=[0.0004 * max(t - 10, 0), 0.0, 0.025]) for t in range(30)])
    seq, camera, masks = _filmed_on_a_table(mesh, poses, [0.0, -0.45, 0.5])
    calls = []
    icp = track._Registrar.icp
    monkeypatch.setattr(track._Registrar, "icp", lambda self, obs, T_cam, **kw: calls.append(1) or icp(self, obs, T_cam, **kw))
    held = track_instance(seq, camera, masks, mesh, 0, poses[0])
    n_held = len(calls)
    calls.clear()
    every = track_instance(seq, camera, masks, mesh, 0, poses[0], config=TrackConfig(still_share=0.0))
    # nothing registered while still: frames 1-9 keep the anchor's refined pose (frame 0 keeps the given one)
    assert np.array_equal(held.poses[1:10], np.repeat(held.poses[1:2], 9, 0))
    assert n_held < len(calls) - 8, (n_held, len(calls))
    t_held, t_every = _errors(held, poses)[0], _errors(every, poses)[0]
    assert t_held.max() < 0.002 and t_held.max() < t_every.max() + 0.001, (t_held.max(), t_every.max())
