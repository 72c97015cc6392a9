"""Every script in examples/ runs as a user would run it, and prints what it promises."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _run(script: str, *args: str, cwd: Path) -> str:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OVOW_CACHE": str(cwd / "cache")}
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, f"{script} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def test_simulate_from_keyframe(tmp_path):
    out = _run("simulate_from_keyframe.py", "--frame", "3", "--seconds", "0.5", cwd=tmp_path)
    assert out.count("moved") >= 3


def test_drop_object_lands_on_the_scene(tmp_path):
    out = _run("drop_object.py", cwd=tmp_path)
    z = float(out.split("rests at z = ")[1].split(" m")[0])
    dropped = float(out.split("dropped from ")[1].split(" m")[0])
    assert 0.02 < z < dropped - 0.2  # it fell and came to rest on the ground or an object


def test_pybullet_loads_every_object(tmp_path):
    out = _run("pybullet_urdf.py", cwd=tmp_path)
    rows = [line for line in out.splitlines() if " kg " in line]
    assert len(rows) >= 3
    assert all(float(r.split("mass ")[1].split(" kg")[0]) > 0 for r in rows)


def test_read_usd_prints_trajectories(tmp_path):
    out = _run("read_usd.py", cwd=tmp_path)
    assert "10 frames at 30 fps, up axis Z" in out
    assert "(rigid):" in out


def test_real_tabletop(tmp_path):
    out = _run("real_tabletop.py", "--scene", "5", "-o", str(tmp_path / "out"), cwd=tmp_path)
    assert "instance(s)" in out
    assert (tmp_path / "out" / "preview.png").is_file()


def test_make_dataset(tmp_path):
    out = _run("make_dataset.py", "-o", str(tmp_path / "ds"), "--seeds", "0:2", "--frames", "6", "--size", "128", cwd=tmp_path)
    assert "wrote 2 pairs" in out
    assert (tmp_path / "ds" / "index.json").is_file()
