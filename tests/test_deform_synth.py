"""Deformable synthetic scenes (issue 7): the soft object stays in view while it deforms."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ovow
from ovow.synth import SynthConfig, generate


def _visible_share(seq_dir, label: str, t: int) -> float:
    """Pixels of ``label``'s mask at frame t over the area of its projected silhouette (convex: a ball)."""
    from PIL import Image
    from scipy.spatial import ConvexHull

    scene = ovow.load(seq_dir / "gt")
    ids = {v: int(k) for k, v in json.loads((seq_dir / "meta.json").read_text())["instances"].items()}
    mask = np.asarray(Image.open(seq_dir / "masks" / f"{t:06d}.png")) == ids[label]
    cam = scene.camera.world_to_camera[t]
    p = scene.world_vertices(label, t) @ cam[:3, :3].T + cam[:3, 3]
    uv = p[:, :2] / p[:, 2:] * scene.camera.K[t][[0, 1], [0, 1]] + scene.camera.K[t][:2, 2]
    return float(mask.sum() / ConvexHull(uv).volume)


@pytest.mark.parametrize("seed", [1, 2])
def test_squashed_ball_is_seen_under_its_plate(tmp_path, seed):
    seq = generate(tmp_path / "ball", SynthConfig(seed=seed, motion="deformable", deformable="ball", n_frames=12,
                                                   size=96, n_objects=2))
    scene = ovow.load(seq / "gt")
    ball = scene.instance(scene.meta["deformable"]["label"])
    height = np.ptp(ball.vertices[..., 2], axis=1)
    squashed = int(np.argmin(height))
    assert height[squashed] < 0.75 * height[0]  # it is squashed ...
    # ... and most of it is in view then (a plate as wide as the ball hid all but a rim at 35 deg)
    assert _visible_share(seq, ball.label, squashed) > 0.6


def test_deformable_suite_cycles_the_kinds():
    from ovow.bench.runner import SUITES

    suite = SUITES["deformable"]
    kinds = [suite.synth_config(seed, "deformable").deformable for seed in range(6)]
    assert kinds == ["ball", "slab", "sponge"] * 2
    # other suites and motions leave the choice to the scene
    assert SUITES["4d"].synth_config(0, "rigid").deformable is None


@pytest.mark.parametrize("kind", ["ball", "slab", "sponge"])
def test_ground_truth_starts_at_rest(kind):
    """Frame 0 of every set-up is at rest: the soft body has settled, and the run from it stays put.

    Not the ball's: its kinematic bar starts PLATE_GAP above it and falls onto it in verify."""
    from ovow.synth.compose import compose

    scene = compose(SynthConfig(seed=2, motion="deformable", deformable=kind, n_frames=24, n_objects=3, size=64))
    soft = scene.instance(scene.meta["deformable"]["label"])
    still = np.linalg.norm(soft.world_vertices(1) - soft.world_vertices(0), axis=1).max()
    assert still < 1e-3  # nothing moves before the pusher, bar or lifter comes
    if kind != "ball":
        report = ovow.verify(scene)
        assert report.stable, report.table()
    if kind == "slab":
        # the lifter lies on the ground under the end at frame 0 and really bends the slab
        lifter = scene.instance([i.label for i in scene.instances if i.label.startswith("lifter")][0])
        assert lifter.world_vertices(0)[:, 2].min() == pytest.approx(0.0, abs=1e-9)
        height = np.ptp(soft.vertices[..., 2], axis=1)
        assert np.abs(height - height[0]).max() > 0.005
