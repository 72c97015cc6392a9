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
