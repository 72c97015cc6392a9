"""Assembly of deformables (issue 7): a soft slab bent over a block keeps resting on it."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import ovow.physics.contact as contact_module
from ovow.physics.assemble import assemble
from ovow.scene import Camera, Instance, Mesh, Motion, Scene, make_pose
from ovow.synth.toy import look_at

BLOCK = (0.05, 0.1, 0.06)  # m; the narrow block the slab bends over
GAP = 0.003  # m; the slab's middle floats this far above the block (a depth bias)


def _slab_over_block(n_frames: int = 6) -> Scene:
    """A 30 cm slab whose middle lies GAP above a narrow block and whose ends sag beside it, to ~2.6 cm above the ground."""
    slab = trimesh.creation.box((0.3, 0.06, 0.02))
    slab = slab.subdivide().subdivide().subdivide()
    rest = np.asarray(slab.vertices)
    frames = []
    for t in range(n_frames):
        v = rest.copy()
        v[:, 2] -= (0.3 + 0.02 * t / max(n_frames - 1, 1)) * v[:, 0] ** 2 / 0.15 ** 2 * 0.1  # ends droop 3.0-3.2 cm
        frames.append(v - v.mean(axis=0))
    frames = np.array(frames)
    # the middle's underside at BLOCK height + GAP, in every frame
    mid = np.abs(rest[:, 0]) < 0.01
    poses = np.stack([make_pose(t=[0, 0, BLOCK[2] + GAP - frames[t][mid, 2].min()]) for t in range(n_frames)])
    colours = np.tile((80, 200, 80, 255), (len(rest), 1))
    soft = Instance("slab_0", Motion.DEFORMABLE, Mesh(frames[0], slab.faces, vertex_colors=colours), poses,
                    vertices=frames, mass=0.15)
    box = trimesh.creation.box(BLOCK)
    block = Instance("block_1", Motion.STATIC, Mesh(box.vertices, box.faces, vertex_colors=np.tile((200, 80, 80, 255), (8, 1))),
                     np.repeat(make_pose(t=[0, 0, BLOCK[2] / 2])[None], n_frames, axis=0))
    K = np.array([[150.0, 0, 63.5], [0, 150.0, 63.5], [0, 0, 1]])
    camera = Camera.static(K, n_frames, 128, 128, world_to_camera=look_at([0.0, -0.6, 0.4], [0.0, 0.0, 0.03]))
    return Scene((soft, block), camera)


def _lowest_over_block(scene: Scene) -> float:
    """Lowest height (m) of the slab over the block's footprint, over all frames."""
    lows = []
    for t in range(scene.n_frames):
        w = scene.world_vertices("slab_0", t)
        over = (np.abs(w[:, 0]) < BLOCK[0] / 2) & (np.abs(w[:, 1]) < BLOCK[1] / 2)
        lows.append(w[over, 2].min())
    return float(min(lows))


def test_slab_bent_over_a_block_is_not_dropped_into_it():
    scene = _slab_over_block()
    assert _lowest_over_block(scene) == pytest.approx(BLOCK[2] + GAP, abs=1e-4)
    out = assemble(scene, ground="scene")
    rec = out.meta["assembly"]["objects"]["slab_0"]
    eps = out.meta["assembly"]["tolerances_m"]["eps"]
    # the centre rule finds the ground under the sagging ends, but the offset stops at the block
    assert rec["offset_m"] <= GAP
    assert _lowest_over_block(out) > BLOCK[2] - eps - 1e-4


def test_without_the_clearance_bound_the_slab_sinks_into_the_block(monkeypatch):
    # the case the bound exists for: the offset to the "ground" under the ends drops the middle into the block
    monkeypatch.setattr(contact_module, "clearance_below", lambda *args, **kwargs: np.inf)
    out = assemble(_slab_over_block(), ground="scene")
    assert _lowest_over_block(out) < BLOCK[2] - 0.01
