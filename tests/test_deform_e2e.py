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
    """A soft slab dropped across a block (16 frames, 128 px) and its reconstruction with the given masks."""
    root = tmp_path_factory.mktemp("slab")
    seq = generate(root / "seq", SynthConfig(seed=0, motion="deformable", deformable="slab", n_frames=16, size=128,
                                             n_objects=2))
    scene = ovow.reconstruct(seq, cache=False)
    return seq, scene


def test_slab_is_one_deformable_instance_watertight_every_frame(slab):
    seq, scene = slab
    gt = ovow.load(seq / "gt")
    motions = sorted(str(i.motion) for i in scene.instances)
    assert motions == sorted(str(i.motion) for i in gt.instances) == ["deformable", "static"]
    (soft,) = [i for i in scene.instances if i.motion == Motion.DEFORMABLE]
    T, V = scene.n_frames, len(soft.mesh.vertices)
    assert soft.vertices.shape == (T, V, 3)
    for t in range(T):
        frame = soft.mesh.with_vertices(soft.vertices[t])
        assert frame.watertight and frame.volume > 0, f"frame {t}"
    # the shape really changes (the ends sag), and it follows the ground truth's bending
    world = np.stack([scene.world_vertices(soft.label, t) for t in range(T)])
    truth = [i for i in gt.instances if i.motion == Motion.DEFORMABLE][0]
    sag_pred = np.ptp(world[-1, :, 2]) - np.ptp(world[0, :, 2])
    sag_true = np.ptp(truth.vertices[-1, :, 2]) - np.ptp(truth.vertices[0, :, 2])
    assert sag_true > 0.02 and abs(sag_pred - sag_true) < 0.5 * sag_true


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
