"""`ovow demo` end to end on a tiny scene: every promised file exists and reloads."""

from __future__ import annotations

import json

import mujoco
import pytest

from ovow.demo import DemoConfig, run_demo
from ovow.errors import OvowError


def test_demo_writes_everything_it_promises(tmp_path, monkeypatch):
    monkeypatch.setenv("OVOW_CACHE", str(tmp_path / "cache"))
    result = run_demo(tmp_path / "demo", DemoConfig(n_frames=8, size=160, n_objects=3))
    out = tmp_path / "demo"
    assert (out / "input" / "gt" / "scene.json").is_file()
    assert (out / "scene" / "scene.json").is_file()
    for fmt, name in (("mjcf", "scene.xml"), ("urdf", "scene.urdf"), ("usd", "scene.usd")):
        assert result.exports[fmt] == out / "export" / name and result.exports[fmt].is_file()
    model = mujoco.MjModel.from_xml_path(str(result.exports["mjcf"]))
    assert model.nkey == 8
    assert result.preview.is_file() and result.preview.stat().st_size > 10_000
    metrics = json.loads((out / "metrics.json").read_text())
    assert 0.0 <= metrics["object_iou"] <= 1.0
    assert "stable" in json.loads((out / "stability.json").read_text())
    summary = result.summary()
    assert "Object-IoU" in summary and str(out / "preview.png") in summary


def test_demo_refuses_a_non_empty_folder(tmp_path):
    (tmp_path / "keep.txt").write_text("user data")
    with pytest.raises(OvowError, match="not empty"):
        run_demo(tmp_path)
    assert (tmp_path / "keep.txt").read_text() == "user data"


def test_the_demo_scenes_box_is_tracked_without_a_flip(tmp_path, monkeypatch):
    """Regression: without masks, a fine ICP pass on the demo's box (two faces and a rounded edge seen)
    walked 7 m along the edge, and the re-registration that followed took a half turn (178.9 deg)."""
    import numpy as np

    import ovow
    from ovow.bench.metrics import evaluate
    from ovow.demo import DemoConfig
    from ovow.io.sequence import open_sequence
    from ovow.scene import rotation_angle_deg
    from ovow.synth import SynthConfig, generate

    monkeypatch.setenv("OVOW_CACHE", str(tmp_path / "cache"))
    c = DemoConfig()
    video = generate(tmp_path / "input", SynthConfig(seed=c.seed, motion=c.motion, n_frames=c.n_frames, size=c.size,
                                                     n_objects=c.n_objects, layout=c.layout))
    scene = ovow.reconstruct(open_sequence(video, masks=False))
    rigid = [inst for inst in scene.instances if inst.motion == "rigid"]
    assert rigid, scene.summary()
    for inst in rigid:
        R = inst.poses[:, :3, :3]
        steps = rotation_angle_deg(R[1:] @ np.swapaxes(R[:-1], 1, 2))
        assert steps.max() < 10.0, (inst.label, steps)  # a frame is 1/30 s
    assert evaluate(ovow.load(video / "gt"), scene)["rot_err_deg"] < 3.0
