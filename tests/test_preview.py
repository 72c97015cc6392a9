"""`ovow preview`: the scene rendered from its own cameras, beside the input frames."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from ovow.errors import OvowError
from ovow.export.collision import scene_hulls
from ovow.io.sequence import ArraySequence
from ovow.preview import preview, render_frames
from ovow.synth.toy import toy_scene


@pytest.fixture(scope="module")
def scene_and_hulls():
    scene = toy_scene(n_frames=4, size=96)
    return scene, scene_hulls(scene, "fast", cache_dir=False)


def test_objects_appear_where_the_camera_projects_them(scene_and_hulls):
    scene, hulls = scene_and_hulls
    # labels out of alphabetical order: ids must follow the instances, not the names
    renamed = [dataclasses.replace(inst, label=f"{name}_{i}") for i, (inst, name) in enumerate(zip(scene.instances, "zya"))]
    scene = scene.with_instances(renamed)
    hulls = {inst.label: hulls[old.label] for inst, old in zip(renamed, scene_and_hulls[0].instances)}
    (ids,) = render_frames(scene, [2], hulls=hulls, segmentation=True)
    for body, inst in enumerate(scene.instances, start=1):
        uv, _ = scene.camera.project(inst.world_vertices(2).mean(axis=0, keepdims=True), 2)
        u, v = np.round(uv[0]).astype(int)
        window = ids[max(v - 2, 0) : v + 3, max(u - 2, 0) : u + 3]
        assert (window == body).any(), f"{inst.label} not rendered at its projected centre ({u}, {v})"


def test_png_contact_sheet_and_mp4(tmp_path, scene_and_hulls):
    scene, hulls = scene_and_hulls
    colors = np.full((scene.n_frames, scene.camera.height, scene.camera.width, 3), 90, np.uint8)
    sheet = preview(scene, tmp_path / "p.png", sequence=ArraySequence(colors), n_frames=2, hulls=hulls)
    img = cv2.imread(str(sheet))
    assert img.shape[0] > img.shape[1] / 2 and img.shape[1] == 640  # two rows of input | render
    video = preview(scene, tmp_path / "p.mp4", hulls=hulls)
    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == scene.n_frames
    cap.release()


def test_bad_requests_say_what_to_do(tmp_path, scene_and_hulls):
    scene, hulls = scene_and_hulls
    with pytest.raises(OvowError, match=".png or .mp4"):
        preview(scene, tmp_path / "p.gif", hulls=hulls)
    with pytest.raises(OvowError, match="same --frames"):
        preview(scene, tmp_path / "p.png", sequence=ArraySequence(np.zeros((2, 8, 8, 3), np.uint8)), hulls=hulls)
    assert not list(tmp_path.iterdir())


def test_headless_gl_is_chosen_when_unset():
    code = (
        "from ovow._mujoco import import_mujoco; import os; m = import_mujoco();"
        "from ovow.preview import render_frames; from ovow.synth.toy import toy_scene;"
        "render_frames(toy_scene(n_frames=1, size=32), [0], collision='fast'); print(os.environ['MUJOCO_GL'])"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() in ("egl", "osmesa")
