"""Deformable tracking (issue 7): template + rigid pose + per-vertex motion from depth."""

from __future__ import annotations

import numpy as np
import pytest

from ovow.io.sequence import ArraySequence
from ovow.recon.deform import DeformConfig, track_deformable
from ovow.scene import Camera, Ground, Instance, Mesh, make_pose
from ovow.synth.toy import look_at

SIZE = 120


def _render(world_vertices, faces, K, E):
    """Depth (metres along +Z) and hit mask of one mesh, by Open3D ray casting."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(world_vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(E), SIZE, SIZE)
    t_hit = scene.cast_rays(rays)["t_hit"].numpy()
    z_per_t = (rays.numpy()[..., 3:] @ E[:3, :3].T)[..., 2]
    hit = np.isfinite(t_hit)
    return np.where(hit, t_hit * z_per_t, 0.0).astype(np.float32), hit


def _squash(vertices, s, shift):
    """A ball squashed by a fraction ``0.35 s`` of its height, resting on z = 0, moved along x."""
    v = vertices.copy()
    v[:, 2] *= 1 - 0.35 * s
    v[:, :2] *= 1 + 0.18 * s
    v[:, 2] -= v[:, 2].min()
    v[:, 0] += shift
    return v


def _sequence(n_frames, deform=True):
    import trimesh

    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.06)
    gt = []
    for t in range(n_frames):
        s = 0.5 - 0.5 * np.cos(2 * np.pi * t / (n_frames - 1)) if deform else 0.0
        gt.append(_squash(ball.vertices, s, 0.004 * t))
    gt = np.array(gt)
    f = SIZE * 1.1
    K = np.array([[f, 0, (SIZE - 1) / 2], [0, f, (SIZE - 1) / 2], [0, 0, 1.0]])
    E = look_at([0.05, -0.35, 0.3], [0.03, 0, 0.04])
    rendered = [_render(v, ball.faces, K, E) for v in gt]
    depths = np.array([d for d, _ in rendered])
    masks = np.array([m for _, m in rendered])
    seq = ArraySequence(np.zeros((n_frames, SIZE, SIZE, 3), np.uint8), depths, K=K)
    camera = Camera.static(K, n_frames, SIZE, SIZE, world_to_camera=E)
    return seq, camera, masks, gt, np.asarray(ball.faces)


def _track(seq, camera, masks, gt, faces, anchor=0):
    centre = gt[anchor].mean(axis=0)
    template = Mesh(gt[anchor] - centre, faces)
    result = track_deformable(seq, camera, masks, template, anchor, make_pose(t=centre), support=Ground())
    world = np.einsum("tij,tvj->tvi", result.poses[:, :3, :3], result.vertices) + result.poses[:, None, :3, 3]
    return template, result, np.linalg.norm(world - gt, axis=2)


def test_squashed_ball_is_tracked_within_a_centimetre():
    seq, camera, masks, gt, faces = _sequence(12)
    template, result, err = _track(seq, camera, masks, gt, faces)
    assert np.median(err) < 0.01, f"median per-vertex error {np.median(err) * 100:.2f} cm"
    assert np.nanmedian(result.residual) < 0.004
    # the squash is recovered (height at mid-sequence), not just the visible top
    mid = len(gt) // 2
    world_mid = result.poses[mid, :3, :3] @ result.vertices[mid].T
    assert abs(np.ptp(world_mid[2]) - np.ptp(gt[mid][:, 2])) < 0.01
    # one topology, watertight and positive volume in every frame: a valid Instance
    inst = Instance("ball_0", "deformable", template, result.poses, vertices=result.vertices)
    for t in range(len(gt)):
        frame_mesh = template.with_vertices(inst.vertices[t])
        assert frame_mesh.watertight and frame_mesh.volume > 0


def test_volume_term_keeps_the_unseen_side_of_a_squashed_ball():
    """Without the volume term the hidden back of the ball follows the flattened top; with it, it bulges."""
    seq, camera, masks, gt, faces = _sequence(9)
    mid = len(gt) // 2
    true_ratio = Mesh(gt[mid], faces).volume / Mesh(gt[0], faces).volume  # 0.91: the squash bulges sideways

    def ratio_error(config):
        centre = gt[0].mean(axis=0)
        template = Mesh(gt[0] - centre, faces)
        result = track_deformable(seq, camera, masks, template, 0, make_pose(t=centre), support=Ground(), config=config)
        return abs(template.with_vertices(result.vertices[mid]).volume / template.volume - true_ratio)

    with_term, without = ratio_error(DeformConfig()), ratio_error(DeformConfig(w_volume=0.0))
    # measured: 0.057 with the term, 0.111 without (the true ratio is 0.91)
    assert with_term < 0.08 and with_term < 0.6 * without, (with_term, without)


def test_rigid_motion_goes_to_the_pose_not_the_shape():
    seq, camera, masks, gt, faces = _sequence(8, deform=False)
    template, result, err = _track(seq, camera, masks, gt, faces)
    # the shape barely changes; the translation along x is carried by poses
    shape_change = np.abs(result.vertices - template.vertices).max(axis=(1, 2))
    assert shape_change.max() < 0.006
    np.testing.assert_allclose(result.poses[-1, 0, 3] - result.poses[0, 0, 3], 0.004 * 7, atol=0.003)
    assert np.median(err) < 0.005


def test_backwards_from_a_middle_anchor_and_unseen_frames():
    seq, camera, masks, gt, faces = _sequence(9)
    masks = masks.copy()
    masks[0] = False  # object not seen at frame 0: it keeps its last tracked shape
    _, result, err = _track(seq, camera, masks, gt, faces, anchor=4)
    assert np.isnan(result.residual[0]) and np.isfinite(result.residual[1])
    np.testing.assert_allclose(result.vertices[0], result.vertices[1])
    assert np.median(err[1:]) < 0.01


def test_bad_masks_shape_is_refused():
    seq, camera, masks, gt, faces = _sequence(3, deform=False)
    with pytest.raises(ValueError, match="masks must be"):
        track_deformable(seq, camera, masks[:2], Mesh(gt[0], faces), 0, np.eye(4), config=DeformConfig())
