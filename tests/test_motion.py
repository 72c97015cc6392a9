"""Motion classification (issue 7): the rigid-fit residual over time, tighter where the view shows nothing new."""

from __future__ import annotations

import numpy as np
from test_deform import _render, _squash  # the same ray-cast ball (tests/ is on sys.path under pytest)

from ovow.recon.motion import MotionConfig, measure_motion, rigid_fit_residual, shape_changes
from ovow.scene import Motion, make_pose

SIZE = 120


def _ball_video(n_frames: int, squash: float, background: float = 0.0):
    """A ball squashed in place by up to ``squash`` (0: rigid), a static camera, depth and masks.

    background : depth (m) where the ball is not (0: no reading)
    """
    import trimesh

    from ovow.io.sequence import ArraySequence
    from ovow.scene import Camera
    from ovow.synth.toy import look_at

    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.06)
    s = squash * np.clip(np.sin(np.linspace(0, np.pi, n_frames)) * 1.5, 0, 1)
    gt = np.array([_squash(ball.vertices, si, 0.0) for si in s])
    f = SIZE * 1.1
    K = np.array([[f, 0, (SIZE - 1) / 2], [0, f, (SIZE - 1) / 2], [0, 0, 1.0]])
    E = look_at([0.05, -0.35, 0.3], [0.0, 0, 0.05])
    rendered = [_render(v, ball.faces, K, E) for v in gt]
    depth = np.array([np.where(m, d, background) for d, m in rendered], np.float32)
    seq = ArraySequence(np.zeros((n_frames, SIZE, SIZE, 3), np.uint8), depth, K=K)
    camera = Camera.static(K, n_frames, SIZE, SIZE, world_to_camera=E)
    centre = gt[0].mean(axis=0)
    return seq, camera, np.array([m for _, m in rendered]), gt[0] - centre, np.asarray(ball.faces), centre


def test_ball_squashed_in_place_is_deformable_and_a_still_one_is_not():
    # the rigid "tracker" keeps the anchor pose: the squash shows only in the residual, and it stays
    # below the loose threshold for turning rigid objects (8 % of the size), so the still-view rule decides
    for squash, expected in ((0.25, Motion.DEFORMABLE), (0.0, Motion.STATIC)):
        seq, camera, masks, verts, faces, centre = _ball_video(12, squash)
        poses = np.tile(make_pose(t=centre), (12, 1, 1))
        residual = rigid_fit_residual(seq, camera, masks, verts, faces, poses)
        assert len(residual) == 3 and residual[2].shape == (12, 3)
        extent = float(np.linalg.norm(np.ptp(verts, axis=0)))
        ev = measure_motion(poses, np.full(12, 0.001), extent=extent, vertices=verts, shape_residual=residual)
        assert ev.motion == expected, (squash, residual[0], residual[1])
        if squash:
            # without the view evidence every frame may show a new side, and the loose thresholds miss it
            loose = measure_motion(poses, np.full(12, 0.001), extent=extent, vertices=verts, shape_residual=residual[:2])
            assert loose.motion == Motion.STATIC


def test_still_frames_use_the_tight_thresholds_only():
    T, extent = 12, 0.15
    distance, free = np.full(T, 0.001), np.full(T, 0.01)
    moderate = free.copy()
    moderate[4:10] = 0.12  # above tau_free_space_still, below tau_free_space
    still = np.ones(T, bool)
    assert shape_changes(distance, moderate, 0, extent, still=still)
    assert not shape_changes(distance, moderate, 0, extent, still=~still)
    assert not shape_changes(distance, moderate, 0, extent)
    # a rise on only two still frames is a glitch
    blip = free.copy()
    blip[4:6] = 0.12
    assert not shape_changes(distance, blip, 0, extent, still=still)


def test_a_slab_bent_at_one_end_is_deformable_on_still_views():
    # measured on deformable suite seed 1: a 27 cm slab on a block, one end lifted; the tracked pose tilts
    # to follow the bend, so the rigid fit degrades by only 1.8-2.1 mm, on half of the frames
    T, extent, anchor = 108, 0.27, 80
    free, still = np.zeros(T), np.ones(T, bool)
    bent = np.full(T, 0.0015)
    bent[:28], bent[82:] = 0.0033, 0.0034
    assert shape_changes(bent, free, anchor, extent, still=still)
    # rigid and static objects stay within 1 mm of their best frame on still views (0.6 mm in the suites)
    rigid = np.full(T, 0.0015)
    rigid[:28], rigid[82:] = 0.0025, 0.0025
    assert not shape_changes(rigid, free, anchor, extent, still=still)


def test_anchor_frame_fitting_its_own_mesh_best_is_not_a_rise():
    # the anchor fits the mesh it was built from; every other frame sits a constant bit worse
    T = 20
    distance = np.full(T, 0.0019)
    free = np.full(T, 0.06)
    distance[0], free[0] = 0.0011, 0.0
    assert not shape_changes(distance, free, 0, 0.17, still=np.ones(T, bool))


def test_a_spinning_ball_counts_as_still_but_a_turning_box_does_not():
    import trimesh

    T = 12
    spin = np.stack([make_pose(R=trimesh.transformations.rotation_matrix(a, [0, 0, 1])[:3, :3])
                     for a in np.linspace(0, 2.0, T)])
    distance = np.full(T, 0.001)
    free = np.full(T, 0.0)
    free[4:10] = 0.12
    eye = np.tile([0.0, -0.8, 0.6], (T, 1))
    for mesh, expected in ((trimesh.creation.icosphere(3, 0.05), Motion.DEFORMABLE),
                           (trimesh.creation.box((0.12, 0.05, 0.05)), Motion.RIGID)):
        ev = measure_motion(spin, np.full(T, 0.001), extent=0.1, vertices=np.asarray(mesh.vertices),
                            shape_residual=(distance, free, eye), config=MotionConfig())
        assert ev.motion == expected


def _camera_video(mesh_true, eyes, anchor_eye=0):
    """Depth and masks of ``mesh_true`` (trimesh) seen from each of ``eyes`` (world camera centres), looking at it."""
    from ovow.io.sequence import ArraySequence
    from ovow.scene import Camera
    from ovow.synth.toy import look_at

    f = SIZE * 1.1
    K = np.array([[f, 0, (SIZE - 1) / 2], [0, f, (SIZE - 1) / 2], [0, 0, 1.0]])
    E = np.array([look_at(eye, [0.0, 0, 0.05]) for eye in eyes])
    rendered = [_render(np.asarray(mesh_true.vertices), np.asarray(mesh_true.faces), K, e) for e in E]
    T = len(eyes)
    seq = ArraySequence(np.zeros((T, SIZE, SIZE, 3), np.uint8), np.array([d for d, _ in rendered]), K=K)
    return seq, Camera(np.broadcast_to(K, (T, 3, 3)), E, SIZE, SIZE), np.array([m for _, m in rendered])


def test_a_side_the_anchor_never_saw_is_no_evidence_of_deformation():
    # the mesh is a ball (what the anchor's view shows); the real object has a bump on the far side,
    # which comes into view when the camera goes round it: the mesh only guessed that side
    import trimesh

    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.06)
    bump = trimesh.creation.icosphere(subdivisions=3, radius=0.035)
    bump.apply_translation([0.0, 0.06, 0.0])
    true = trimesh.util.concatenate([ball, bump])
    true.apply_translation([0, 0, 0.06])
    T = 12
    eyes = [[0.05, -0.4, 0.3]] * 6 + [[-0.05, 0.4, 0.3]] * 6  # front (anchor), then from behind
    seq, camera, masks = _camera_video(true, eyes)
    poses = np.tile(make_pose(t=[0, 0, 0.06]), (T, 1, 1))
    verts, faces = np.asarray(ball.vertices), np.asarray(ball.faces)
    extent = float(np.linalg.norm(np.ptp(verts, axis=0)))
    for config, expected in ((MotionConfig(), Motion.STATIC), (MotionConfig(facing_cos=-1.0), Motion.DEFORMABLE)):
        residual = rigid_fit_residual(seq, camera, masks, verts, faces, poses, config, anchor=0)
        ev = measure_motion(poses, np.full(T, 0.001), extent=extent, vertices=verts, shape_residual=residual,
                            config=config)
        assert ev.motion == expected, (config.facing_cos, residual[0])


def test_a_still_object_whose_tracked_pose_slid_is_not_deformable():
    # a static ball under a static camera; the tracker slid it 15 mm on frames 4-9 (as on a cone under
    # an orbiting camera): the anchor pose explains those frames, so they show no shape change
    seq, camera, masks, verts, faces, centre = _ball_video(12, 0.0)
    poses = np.tile(make_pose(t=centre), (12, 1, 1))
    poses[4:10, 0, 3] += 0.015
    extent = float(np.linalg.norm(np.ptp(verts, axis=0)))
    for config, deforming in ((MotionConfig(), False), (MotionConfig(anchor_fit_radius=0.0), True)):
        distance, free, _ = rigid_fit_residual(seq, camera, masks, verts, faces, poses, config, anchor=0)
        assert shape_changes(distance, free, 0, extent, config, still=np.ones(12, bool)) == deforming, distance
    # ... or lost it on frames 4-9 and put it 8.5 cm away: the anchor pose still explains them
    far = poses.copy()
    far[4:10, 0, 3] += 0.085
    for config, deforming in ((MotionConfig(), False), (MotionConfig(anchor_fit_radius=0.03), True)):
        distance, free, _ = rigid_fit_residual(seq, camera, masks, verts, faces, far, config, anchor=0)
        assert shape_changes(distance, free, 0, extent, config, still=np.ones(12, bool)) == deforming, distance
    # a squash in place is not explained by the anchor pose either: it stays deformable
    seq, camera, masks, verts, faces, centre = _ball_video(12, 0.25)
    residual = rigid_fit_residual(seq, camera, masks, verts, faces, poses, anchor=0)
    ev = measure_motion(poses, np.full(12, 0.001), extent=extent, vertices=verts, shape_residual=residual)
    assert ev.motion == Motion.DEFORMABLE


def test_free_space_along_the_outline_is_not_counted():
    # a pose one pixel off leaves a sliver of "seen past" pixels along the outline, not a region
    seq, camera, masks, verts, faces, centre = _ball_video(4, 0.0, background=1.0)
    poses = np.tile(make_pose(t=centre), (4, 1, 1))
    poses[1:, 0, 3] += 0.004  # ~1.3 px at this distance
    _, edge, _ = rigid_fit_residual(seq, camera, masks, verts, faces, poses, MotionConfig(free_space_edge_px=0),
                                    anchor=0)
    _, inner, _ = rigid_fit_residual(seq, camera, masks, verts, faces, poses, anchor=0)
    assert edge[1:].min() > 0.02 and inner[1:].max() < 0.005, (edge, inner)


def test_frames_that_repeat_the_last_one_are_fitted_once(monkeypatch):
    # a still ball under a still camera at a kept pose: every frame repeats the first exactly, so it is fitted
    # once and the others take its residual; a ball being squashed is fitted at every frame that differs
    import ovow.recon.motion as motion

    fits = []
    fit = motion._fit
    monkeypatch.setattr(motion, "_fit", lambda *a: fits.append(1) or fit(*a))
    for squash in (0.0, 0.25):
        seq, camera, masks, verts, faces, centre = _ball_video(10, squash)
        poses = np.tile(make_pose(t=centre), (10, 1, 1))
        fits.clear()
        distance, free, _ = rigid_fit_residual(seq, camera, masks, verts, faces, poses, anchor=0)
        repeats = sum(np.array_equal(seq[t].depth, seq[t - 1].depth) for t in range(1, 10))
        if squash:
            assert 0 < repeats < 9 and len(fits) >= 10 - repeats, (repeats, len(fits))
        else:
            assert repeats == 9 and len(fits) == 1
            assert np.all(distance == distance[0]) and np.all(free == free[0])
