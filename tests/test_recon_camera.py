"""Camera stage: static detection, keyframe odometry against ground truth, lost frames, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from ovow.errors import ReconstructionError
from ovow.io.sequence import ArraySequence
from ovow.recon.camera import CameraConfig, auto_stride, scaled_intrinsics, track_camera
from ovow.recon.geometry import render_rgbd
from ovow.scene import Camera, Mesh, invert_se3, make_pose
from ovow.synth.toy import look_at, toy_scene


def _film(n_frames: int, eyes: np.ndarray | None = None, motion: str = "static", size: int = 128):
    """Toy objects on a slab filmed from ``eyes`` (T, 3) (default: the toy scene's fixed camera)."""
    scene = toy_scene(n_frames, motion, 3, seed=1, size=size)
    slab = trimesh.creation.box([1.6, 1.6, 0.02])
    meshes = [inst.mesh for inst in scene.instances] + [Mesh(slab.vertices, slab.faces)]
    poses = np.stack([inst.poses for inst in scene.instances] + [np.repeat(make_pose(t=[0, 0, -0.01])[None], n_frames, 0)])
    camera = scene.camera
    if eyes is not None:
        E = np.stack([look_at(e, [0.0, 0.0, 0.0]) for e in eyes])
        camera = Camera(camera.K, E, size, size)
    colors = np.array([[200, 40, 40], [40, 200, 40], [40, 40, 200], [150, 140, 120]], np.uint8)
    return render_rgbd(meshes, poses, camera, colors=colors), camera


def test_static_camera_is_detected_not_assumed():
    seq, _ = _film(6, motion="rigid")  # one object moves; the camera does not
    result = track_camera(seq)
    assert result.static
    assert np.allclose(result.camera.world_to_camera, np.eye(4))
    assert result.camera.K.shape == (6, 3, 3) and np.allclose(result.camera.K[3], seq.K)
    assert result.report()["static"] is True


def test_moving_camera_follows_ground_truth():
    T = 8
    eyes = np.stack([[0.25 * np.sin(0.5 * t / T), -0.6 + 0.04 * t / T, 0.7] for t in range(T)])
    seq, camera = _film(T, eyes)
    result = track_camera(seq)
    assert not result.static
    # recon world = camera 0: the ground-truth extrinsics re-expressed relative to frame 0
    truth = camera.world_to_camera @ invert_se3(camera.world_to_camera[0])
    got = result.camera.world_to_camera
    assert np.allclose(got[0], np.eye(4))
    centre_err = np.linalg.norm(result.camera.centers - (invert_se3(truth)[:, :3, 3]), axis=1)
    travelled = np.linalg.norm(eyes[-1] - eyes[0])
    assert travelled > 0.1
    assert centre_err.max() < 0.1 * travelled, centre_err
    assert result.lost == []


def test_keyframes_start_when_the_view_changes():
    T = 6
    eyes = np.stack([[0.5 * np.sin(1.2 * t / T), -0.6, 0.7] for t in range(T)])
    seq, _ = _film(T, eyes)
    result = track_camera(seq, config=CameraConfig(keyframe_distance=0.05))
    assert len(result.keyframes) > 1 and result.keyframes[0] == 0


def test_frame_without_depth_is_lost_and_holds_its_pose():
    T = 5
    eyes = np.stack([[0.2 * t / T, -0.6, 0.7] for t in range(T)])
    seq, _ = _film(T, eyes)
    depths = np.array([f.depth for f in seq])
    depths[3] = 0.0
    holed = ArraySequence(np.array([f.color for f in seq]), depths, K=seq.K)
    result = track_camera(holed)
    assert 3 in result.lost
    assert np.allclose(result.camera.world_to_camera[3], result.camera.world_to_camera[2])


def test_single_frame_is_a_static_camera():
    seq, _ = _film(1)
    result = track_camera(seq)
    assert result.static and result.camera.n_frames == 1


def test_missing_intrinsics_is_a_clear_error():
    seq, _ = _film(2)
    bare = ArraySequence(np.array([f.color for f in seq]), np.array([f.depth for f in seq]))
    with pytest.raises(ReconstructionError, match="intrinsics"):
        track_camera(bare)


def test_stride_and_scaled_intrinsics():
    assert auto_stride(512, 512, 160) == 3 and auto_stride(100, 80, 160) == 1
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    Ks = scaled_intrinsics(K, 2)
    # pixel (u, v) of the full image is (u / 2, v / 2) of image[::2, ::2]
    p = np.array([0.1, -0.05, 1.2])
    uv = (K @ p)[:2] / p[2]
    uvs = (Ks @ p)[:2] / p[2]
    assert np.allclose(uvs, uv / 2)
