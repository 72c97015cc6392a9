"""Deformable objects end to end (issue 7): synth -> reconstruct -> MJCF flex and USD points."""

from __future__ import annotations

import numpy as np
import pytest

import ovow
from ovow.export import to_mjcf, to_usd
from ovow.recon.motion import MotionConfig, measure_motion, shape_changes
from ovow.scene import Motion, make_pose
from ovow.synth import SynthConfig, generate


@pytest.fixture(scope="module")
def slab(tmp_path_factory):
    """A soft slab settled across a block and bent by a lifter (32 frames, 128 px: a shorter clip lifts too little), reconstructed with the given masks."""
    root = tmp_path_factory.mktemp("slab")
    seq = generate(root / "seq", SynthConfig(seed=0, motion="deformable", deformable="slab", n_frames=32, size=128,
                                             n_objects=3))
    scene = ovow.reconstruct(seq, cache=False)
    return seq, scene


def test_slab_is_one_deformable_instance_watertight_every_frame(slab):
    seq, scene = slab
    gt = ovow.load(seq / "gt")
    motions = sorted(str(i.motion) for i in scene.instances)
    assert sorted(str(i.motion) for i in gt.instances) == ["deformable", "rigid", "static"]
    # at 128 px the 2 cm lifter under the slab's end may be lost; the slab and its block are not
    assert motions.count("deformable") == 1 and "static" in motions
    (soft,) = [i for i in scene.instances if i.motion == Motion.DEFORMABLE]
    T, V = scene.n_frames, len(soft.mesh.vertices)
    assert soft.vertices.shape == (T, V, 3)
    for t in range(T):
        frame = soft.mesh.with_vertices(soft.vertices[t])
        assert frame.watertight and frame.volume > 0, f"frame {t}"
    # the shape really changes (the lifted end flattens the sag), and it follows the ground truth's bending
    world = np.stack([scene.world_vertices(soft.label, t) for t in range(T)])
    truth = [i for i in gt.instances if i.motion == Motion.DEFORMABLE][0]
    height_true = np.ptp(truth.vertices[..., 2], axis=1)
    bent = int(np.argmax(np.abs(height_true - height_true[0])))
    bend_true = height_true[bent] - height_true[0]
    bend_pred = np.ptp(world[bent, :, 2]) - np.ptp(world[0, :, 2])
    assert abs(bend_true) > 0.005 and abs(bend_pred - bend_true) < 0.5 * abs(bend_true)


def test_deformable_exports_flex_and_time_sampled_points(slab, tmp_path):
    import mujoco
    from pxr import Usd, UsdGeom

    _, scene = slab
    (soft,) = [i for i in scene.instances if i.motion == Motion.DEFORMABLE]
    path = to_mjcf(scene, tmp_path / "mjcf", cache_dir=tmp_path / "tets")
    model = mujoco.MjModel.from_xml_path(str(path))
    data = mujoco.MjData(model)
    assert model.nflex == 1
    mujoco.mj_resetDataKeyframe(model, data, 0)
    for _ in range(500):
        mujoco.mj_step(model, data)
    assert data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0
    assert np.isfinite(data.flexvert_xpos).all() and data.flexvert_xpos[:, 2].min() > -0.01

    usd = to_usd(scene, tmp_path / "usd")
    stage = Usd.Stage.Open(str(usd))
    meshes = [UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    timed = [m for m in meshes if m.GetPointsAttr().GetNumTimeSamples() == scene.n_frames]
    assert len(timed) == 1
    t = scene.n_frames - 1
    np.testing.assert_allclose(np.array(timed[0].GetPointsAttr().Get(t)), soft.vertices[t], atol=1e-5)


def test_shape_change_is_measured_both_ways():
    T = 12
    distance, free = np.full(T, 0.001), np.full(T, 0.002)
    assert not shape_changes(distance, free, 0, 0.1)
    grown = distance.copy()
    grown[5:9] = 0.02  # points off the rigid template for four frames: deformation
    assert shape_changes(grown, free, 0, 0.1)
    blip = distance.copy()
    blip[5:7] = 0.02  # two frames are a glitch, not a lasting shape change
    assert not shape_changes(blip, free, 0, 0.1)
    through = free.copy()
    through[6:] = 0.3  # the camera sees past the template (compressed along the view)
    assert shape_changes(distance, through, 0, 0.1)
    # the shape evidence decides deformable even for an object whose pose stays put
    poses = np.tile(make_pose(), (T, 1, 1))
    ev = measure_motion(poses, np.full(T, 0.001), shape_residual=(grown, free), config=MotionConfig())
    assert ev.motion == Motion.DEFORMABLE
    assert measure_motion(poses, np.full(T, 0.001), shape_residual=(distance, free)).motion == Motion.STATIC


def test_flex_is_unstrained_at_the_start_frame(tmp_path):
    """The flex's rest shape is the surface at the model's start frame, not the tracker's template."""
    import mujoco
    import trimesh

    from ovow.export.mjcf import build_spec
    from ovow.scene import Camera, Instance, Mesh, Scene
    from ovow.synth.toy import look_at

    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    scales = np.array([[1.0, 1.0, 0.9], [1.0, 1.0, 1.0], [1.1, 1.1, 0.8]])  # frame 0 is not the template (frame 1)
    frames = np.stack([ball.vertices * s for s in scales])
    poses = np.stack([make_pose(t=[0, 0, 0.05 * s[2] + 0.001]) for s in scales])
    soft = Instance("ball_0", Motion.DEFORMABLE, Mesh(frames[1], ball.faces), poses, vertices=frames, mass=0.1)
    K = np.array([[80.0, 0, 31.5], [0, 80.0, 31.5], [0, 0, 1]])
    scene = Scene((soft,), Camera.static(K, 3, 64, 64, world_to_camera=look_at([0, -0.5, 0.3], [0, 0, 0.05])))
    for frame in (0, 2):
        spec, _ = build_spec(scene, frame=frame, cache_dir=tmp_path)
        model = spec.compile()
        data = mujoco.MjData(model)
        for t in range(3):
            mujoco.mj_resetDataKeyframe(model, data, t)
            mujoco.mj_forward(model, data)
            flex_q = data.qpos  # the flex's slide joints: its mocap parent has none
            if t == frame:
                # no strain to spring back from: microns (tets vs grid); pytetwild's tetrahedra differ from call
                # to call: a fresh-clone CI run reached 0.107 mm (six local runs stayed under 0.1); the strained frames move > 1 mm
                np.testing.assert_allclose(flex_q, 0.0, atol=2.5e-4)
            else:
                assert np.abs(flex_q).max() > 1e-3
            # every keyframe still reproduces its frame's surface (an affine squash is exact)
            lo = data.flexvert_xpos[:, 2].min()
            assert lo == pytest.approx((frames[t][:, 2] + poses[t][2, 3]).min(), abs=2e-3)
