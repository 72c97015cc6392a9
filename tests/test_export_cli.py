"""``ovow export`` and ``ovow.export.export``: all formats into one folder, errors leave nothing behind."""

from __future__ import annotations

import json

import mujoco
import pytest

from ovow.cli import main
from ovow.errors import ExportError
from ovow.export import export, resolve_formats
from ovow.synth.toy import toy_scene


@pytest.fixture
def bundle(tmp_path):
    path = tmp_path / "scene"
    toy_scene(4, "rigid", 3).save(path)
    return path


def test_export_all_formats(bundle, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["export", str(bundle), "-o", str(out), "--format", "all", "--cache", str(tmp_path / "cache")])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "mjcf:" in printed and "hull(s)" in printed
    for name in ("scene.xml", "scene.urdf", "scene.usd", "export_report.json"):
        assert (out / name).is_file(), name
    report = json.loads((out / "export_report.json").read_text())
    assert report["format"] == ["mjcf", "urdf", "usd"]
    assert set(report["collision"]["objects"]) == {"box_0", "cylinder_1", "sphere_2"}
    assert all(v["n_hulls"] >= 1 for v in report["collision"]["objects"].values())
    model = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))
    assert model.nkey == 4


def test_export_one_format_with_options(bundle, tmp_path):
    out = tmp_path / "out"
    argv = ["export", str(bundle), "-o", str(out), "--format", "mjcf", "--frame", "2", "--fix-static",
            "--collision", "hull", "--no-cache"]
    assert main(argv) == 0
    assert sorted(p.name for p in out.iterdir()) == ["assets", "export_report.json", "scene.xml"]
    report = json.loads((out / "export_report.json").read_text())
    assert report["mjcf"]["frame"] == 2
    model = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))
    assert model.njnt == 1  # only the rigid mover keeps its free joint


def test_bad_input_exits_2_and_writes_nothing(bundle, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["export", str(bundle), "-o", str(out), "--format", "obj", "--no-cache"]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown export format" in err and len(err.splitlines()) == 1
    assert not out.exists()
    assert main(["export", str(bundle), "-o", str(out), "--frame", "9", "--no-cache"]) == 2
    assert not out.exists()


def test_resolve_formats():
    assert resolve_formats("all") == ["mjcf", "urdf", "usd"]
    assert resolve_formats("usd,mjcf") == ["mjcf", "usd"]
    with pytest.raises(ExportError):
        resolve_formats([])


def test_export_api_refuses_non_empty_output(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    with pytest.raises(Exception, match="not empty"):
        export(toy_scene(2, "static", 1), out, "mjcf", cache_dir=False)
    assert (out / "mine.txt").read_text() == "keep me"


def test_hostile_labels_all_formats_stay_inside_out(tmp_path):
    from ovow import Instance

    scene = toy_scene(2, "rigid", 4)
    labels = ['<a "b">', "Ñandú 日本", "x" * 200, "a b"]
    scene = scene.with_instances([Instance(lbl, i.motion, i.mesh, i.poses) for lbl, i in zip(labels, scene.instances)])
    out = tmp_path / "out"
    report = export(scene, out, "all", cache_dir=tmp_path / "cache")
    written = [p for p in tmp_path.rglob("*") if p.is_file() and "cache" not in p.parts]
    assert written and all(out in p.parents for p in written)
    assert all(p.name.isascii() and len(p.name) <= 100 for p in written)
    assert sorted(report["mjcf"]["names"]) == sorted(labels)
    assert mujoco.MjModel.from_xml_path(str(out / "scene.xml")).nbody == 2 + len(labels)  # world, camera, objects


def test_export_straight_from_an_rgbd_folder(tmp_path, monkeypatch):
    """`ovow export INPUT` on a video folder runs recon + assemble first (DESIGN.md CLI)."""
    import mujoco

    from ovow.synth import SynthConfig, generate

    monkeypatch.setenv("OVOW_CACHE", str(tmp_path / "cache"))
    seq = generate(tmp_path / "seq", SynthConfig(seed=2, n_frames=4, size=128, n_objects=3))
    out = tmp_path / "out"
    assert main(["export", str(seq), "--format", "mjcf", "-o", str(out), "--collision", "hull"]) == 0
    model = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))
    assert model.nkey == 4 and model.nbody >= 3  # world, camera, and at least one object
