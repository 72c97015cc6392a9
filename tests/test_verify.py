"""MuJoCo verification (ovow.physics.verify): stability, validity, report, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ovow.cli import main
from ovow.errors import OvowError
from ovow.physics.assemble import assemble, shift_z
from ovow.physics.verify import StabilityReport, verify
from ovow.synth.compose import compose
from ovow.synth.config import SynthConfig
from ovow.synth.toy import toy_scene

# the synthetic scenes are settled in MuJoCo on their meshes' convex hulls, so "hull" is
# the geometry they are at rest on (and the fastest preset)
HULL = {"collision": "hull", "cache_dir": False}


@pytest.fixture(scope="module")
def boxes():
    """Three toy objects that rest in stable equilibrium (box, cylinder, box)."""
    scene = toy_scene(n_frames=4, n_objects=5, seed=4)
    keep = [inst for inst in scene.instances if inst.label.startswith(("box", "cylinder"))]
    return scene.with_instances(keep)


@pytest.mark.parametrize(
    "config",
    [
        SynthConfig(seed=1, layout="spread", n_frames=6, size=64),
        SynthConfig(seed=2, layout="stacked", n_frames=6, size=64),
        SynthConfig(seed=3, layout="touching", motion="rigid", n_frames=12, size=64),
    ],
    ids=["spread", "stacked", "touching-rigid"],
)
def test_generated_scenes_are_stable_and_valid(config):
    scene = compose(config)
    report = verify(scene, **HULL)
    assert report.stable, report.table()
    assert report.valid, report.table()
    assert not report.warnings
    assert [o.label for o in report.objects] == scene.labels


def test_floating_object_falls_and_is_invalid(boxes):
    label = boxes.labels[1]
    report = verify(shift_z(boxes, {label: 0.04}), **HULL)
    row = next(o for o in report.objects if o.label == label)
    assert row.float_gap == pytest.approx(0.04, abs=2e-3)
    assert row.max_displacement == pytest.approx(0.04, abs=0.01)
    assert not row.valid and not row.stable
    assert not report.stable and not report.valid
    others = [o for o in report.objects if o.label != label]
    assert all(o.stable and o.valid for o in others)


def test_sunk_object_is_reported_as_penetrating(boxes):
    label = boxes.labels[0]
    report = verify(shift_z(boxes, {label: -0.015}), **HULL)
    row = next(o for o in report.objects if o.label == label)
    assert row.penetration == pytest.approx(0.015, abs=2e-3)
    assert row.float_gap == 0.0
    assert not report.valid


def test_fix_static_welds_static_objects(boxes):
    static = next(inst.label for inst in boxes.instances if inst.motion.value == "static")
    report = verify(shift_z(boxes, {static: 0.04}), fix_static=True, **HULL)
    row = next(o for o in report.objects if o.label == static)
    assert row.max_displacement < 1e-6
    assert report.fix_static and not report.valid


def test_assembly_makes_a_perturbed_scene_stable(boxes):
    scene = shift_z(boxes, {boxes.labels[1]: 0.035, boxes.labels[2]: -0.02})
    assert not verify(scene, **HULL).valid
    report = verify(assemble(scene), **HULL)
    assert report.stable and report.valid, report.table()


def test_thresholds_are_overridable(boxes):
    scene = shift_z(boxes, {boxes.labels[1]: 0.01})
    assert verify(scene, **HULL).stable  # a 1 cm fall is within the default 2 cm
    assert not verify(scene, max_displacement=0.005, **HULL).stable
    with pytest.raises(OvowError, match="valid options"):
        verify(scene, max_disp=0.1, **HULL)
    with pytest.raises(OvowError, match="seconds"):
        verify(scene, seconds=0, **HULL)


def test_report_serialises_and_prints(boxes):
    report = verify(boxes, frame=-1, seconds=0.5, **HULL)
    assert isinstance(report, StabilityReport)
    assert report.frame == boxes.n_frames - 1
    assert report.steps == 250 and report.seconds == pytest.approx(0.5)
    d = json.loads(report.to_json())
    assert d["stable"] is True and d["valid"] is True
    assert {o["label"] for o in d["objects"]} == set(boxes.labels)
    assert d["realtime_factor"] > 0
    table = report.table()
    assert "simulation stability: STABLE" in table and "valid scene: VALID" in table
    for label in boxes.labels:
        assert label in table
    with pytest.raises(OvowError, match="out of range"):
        verify(boxes, frame=99, **HULL)


def test_video_frames_are_rendered(boxes, tmp_path):
    out = tmp_path / "frames"
    verify(boxes, seconds=0.2, video=out, **HULL)
    frames = sorted(out.glob("*.png"))
    assert len(frames) == 7  # the start, then every 1/30 s up to 0.2 s
    import cv2

    img = cv2.imread(str(frames[0]))
    assert img.shape == (boxes.camera.height, boxes.camera.width, 3) and img.std() > 1


def test_deformable_is_reported_by_its_centre(boxes):
    import trimesh

    from ovow.scene import Instance, Mesh, Motion, make_pose

    cube = trimesh.creation.box((0.08, 0.08, 0.08))
    mesh = Mesh(cube.vertices, cube.faces)
    T = boxes.n_frames
    soft = Instance(
        "sponge_9", Motion.DEFORMABLE, mesh, np.repeat(make_pose(t=[0.0, 0.0, 0.1])[None], T, axis=0),
        vertices=np.repeat(mesh.vertices[None], T, axis=0),
    )
    report = verify(boxes.with_instances([*boxes.instances, soft]), seconds=0.5, **HULL)
    row = next(o for o in report.objects if o.label == "sponge_9")
    assert row.motion == "deformable" and row.max_rotation is None and row.penetration is None
    assert row.max_displacement > 0.04  # it was 6 cm above the ground: it falls
    assert not report.stable


def test_cli_verify_reports_unstable_with_exit_code_zero(boxes, tmp_path, capsys):
    src = tmp_path / "scene"
    shift_z(boxes, {boxes.labels[1]: 0.04}).save(src)
    out = tmp_path / "report.json"
    assert main(["verify", str(src), "--collision", "hull", "--no-cache", "--json", str(out), "--seconds", "1"]) == 0
    printed = capsys.readouterr().out
    assert "UNSTABLE" in printed and "INVALID" in printed
    d = json.loads(out.read_text())
    assert d["stable"] is False and d["valid"] is False
    assert main(["verify", str(tmp_path / "missing")]) == 2


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(6))
def test_generated_scenes_are_stable_with_decomposed_hulls(seed):
    layout = ["spread", "touching", "stacked"][seed % 3]
    scene = compose(SynthConfig(seed=seed, layout=layout, motion="rigid" if seed % 2 else "static", n_frames=12, size=64))
    report = verify(scene, collision="default")
    assert report.stable, report.table()
    assert np.isfinite([o.max_displacement for o in report.objects]).all()
