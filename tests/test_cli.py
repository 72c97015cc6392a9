"""The ``ovow`` command: version, inspect on bundles and inputs, exit codes, one-line errors, light import."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import ovow
from ovow import cli
from ovow.synth.toy import toy_scene

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REAL = SHARED / "data" / "real-tabletop"
HEAVY = ("torch", "open3d", "mujoco", "pxr", "coacd", "trimesh", "cv2", "pytetwild")


def run_ovow(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ovow.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=120)


def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def test_version():
    out = run_ovow("--version")
    assert out.returncode == 0 and out.stdout.strip() == f"ovow {ovow.__version__}"


def test_no_command_prints_help_and_fails(capsys):
    assert cli.main([]) == 2
    assert "usage: ovow" in capsys.readouterr().err


def test_inspect_bundle(tmp_path):
    scene = toy_scene(6, "rigid", n_objects=3, seed=3)
    scene.save(tmp_path / "b")
    out = run_ovow("inspect", str(tmp_path / "b"))
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "scene: 3 instance(s), 6 frame(s) at 30 fps" in text
    for inst in scene.instances:
        line = next(ln for ln in text.splitlines() if ln.strip().startswith(inst.label))
        assert inst.motion.value in line and str(len(inst.mesh.vertices)) in line and "yes" in line
    assert "camera: 128x128" in text and "source: ovow.synth.toy" in text


def test_inspect_real_rgbd_folder():
    out = run_ovow("inspect", str(REAL / "scene0"))
    assert out.returncode == 0, out.stderr
    assert "input: rgbd-dir" in out.stdout and "frames: 1 at 30 fps" in out.stdout and "640x480" in out.stdout
    assert "fx=612.937 fy=613.173 cx=322.549 cy=248.158" in out.stdout
    assert "depth: 0.661 / 0.876 / 8.992 m" in out.stdout and "masks: none" in out.stdout


def test_inspect_input_options(tmp_path, capsys):
    root = tmp_path / "seq"
    for t in range(5):
        (root / "rgb").mkdir(parents=True, exist_ok=True)
        (root / "depth").mkdir(exist_ok=True)
        (root / "mine").mkdir(exist_ok=True)
        cv2.imwrite(str(root / "rgb" / f"{t:06d}.png"), np.full((8, 10, 3), 9 * t, np.uint8))
        cv2.imwrite(str(root / "depth" / f"{t:06d}.png"), np.full((8, 10), 100 * (t + 1), np.uint16))
        cv2.imwrite(str(root / "mine" / f"{t:06d}.png"), np.full((8, 10), 5, np.uint8))
    assert cli.main(["inspect", str(root)]) == 2
    err = capsys.readouterr().err
    assert "cam_K.txt is missing" in err and "--intrinsics" in err
    code = cli.main(["inspect", str(root), "--intrinsics", "10,11,5,4", "--depth-scale", "0.01",
                     "--frames", "1:5:2", "--masks", str(root / "mine")])
    out = capsys.readouterr().out
    assert code == 0
    assert "frames: 2 at 30 fps" in out and "fx=10.000 fy=11.000 cx=5.000 cy=4.000" in out
    assert "depth: 2.000 / 3.000 / 4.000 m" in out and "masks: yes, 1 instance id(s) [5]" in out


@pytest.mark.parametrize("kind", ["missing", "empty", "hostile", "bad-option"])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, kind):
    target = tmp_path / "thing"
    args = ["inspect", str(target)]
    if kind == "empty":
        target.mkdir()
    elif kind == "hostile":
        toy_scene(2, "static", n_objects=2).save(target)
        doc = json.loads((target / "scene.json").read_text())
        doc["instances"][0]["label"] = "../evil"
        doc["instances"][1]["friction"] = -1
        (target / "scene.json").write_text(json.dumps(doc))
    elif kind == "bad-option":
        args = ["inspect", str(REAL / "scene0"), "--frames", "every other"]
    before = _tree(tmp_path)
    out = run_ovow(*args, cwd=tmp_path)
    assert out.returncode == 2 and out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ovow inspect: error: "), out.stderr
    assert _tree(tmp_path) == before
    if kind == "hostile":  # every problem, of every instance, is on the one line
        assert "not safe as a file name" in lines[0] and "friction must be finite" in lines[0]


def test_internal_failure_exits_1(monkeypatch, capsys):
    def broken(seq):
        raise RuntimeError("boom")

    monkeypatch.setattr("ovow.io.inspect.describe_sequence", broken)
    assert cli.main(["inspect", str(REAL / "scene0")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("ovow inspect: internal error: RuntimeError: boom") and "-vv" in err
    with pytest.raises(RuntimeError):
        cli.main(["-vv", "inspect", str(REAL / "scene0")])


@pytest.mark.parametrize("code", [["-c", "import ovow, ovow.cli"], ["-m", "ovow.cli", "--version"]])
def test_import_ovow_loads_no_heavy_library(code):
    # the second case builds every subcommand's parser, which must stay as light as the import
    out = subprocess.run([sys.executable, "-X", "importtime", *code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    # importtime lines: "import time: self | cumulative | package", nested names indented
    loaded = {line.rsplit("|", 1)[-1].strip().split(".")[0] for line in out.stderr.splitlines() if "|" in line}
    assert "ovow" in loaded and "numpy" in loaded
    assert not loaded & set(HEAVY), sorted(loaded & set(HEAVY))
