"""Lighting stage: an equirectangular environment map from background pixels."""

from __future__ import annotations

import numpy as np
import pytest

from ovow.errors import InputError
from ovow.io.sequence import ArraySequence
from ovow.recon.lighting import (
    LightingConfig,
    directions_to_equirect,
    equirect_directions,
    estimate_lighting,
    rotate_lighting,
    srgb_to_linear,
)
from ovow.scene import Camera
from ovow.synth.toy import look_at

SUN = np.array([0.3, 0.5, 0.81]) / np.linalg.norm([0.3, 0.5, 0.81])


def _radiance(d: np.ndarray) -> np.ndarray:
    """Known linear radiance per world direction: a colour gradient plus a bright spot at SUN."""
    base = np.stack([0.25 + 0.2 * d[..., 0], 0.25 + 0.2 * d[..., 1], 0.3 + 0.25 * d[..., 2]], axis=-1)
    spot = (d @ SUN > np.cos(np.radians(6)))[..., None] * 0.5
    return np.clip(base + spot, 0, 1)


def _linear_to_srgb(c):
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)


def _camera_and_images(targets, size=96, f=40.0):
    """Wide cameras at the origin looking at ``targets``; each pixel shows _radiance of its world ray."""
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1]])
    E = np.stack([look_at([0, 0, 0], t) for t in targets])
    camera = Camera(np.repeat(K[None], len(E), 0), E, size, size)
    cols, rows = np.meshgrid(np.arange(size), np.arange(size))
    d_cam = np.stack([(cols - K[0, 2]) / f, (rows - K[1, 2]) / f, np.ones(cols.shape)], axis=-1)
    images = []
    for t in range(len(E)):
        d = d_cam @ camera.camera_to_world(t)[:3, :3].T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        images.append(np.rint(_linear_to_srgb(_radiance(d)) * 255).astype(np.uint8))
    return camera, np.stack(images)


def test_map_reproduces_the_seen_radiance_and_finds_the_sun():
    targets = [[1, 0, 0.5], [0, 1, 0.6], [-1, 0, 0.5], [0, -1, 0.4], [0.35, 0.55, 1.0]]
    camera, images = _camera_and_images(targets)
    seq = ArraySequence(images)
    light = estimate_lighting(seq, camera, None, up=np.array([0, 0, 1.0]))
    env = light.environment
    cfg = LightingConfig()
    assert env.shape == (cfg.height, cfg.width, 3) and env.dtype == np.float32
    dirs = equirect_directions(cfg.width, cfg.height)
    truth = _radiance(dirs)
    # bins well inside the views (a band around the horizon, away from the spot) match the truth
    band = (np.abs(dirs[..., 2]) < 0.3) & (dirs @ SUN < 0.8)
    assert np.abs(env[band] - truth[band]).mean() < 0.02
    assert np.degrees(np.arccos(light.sun_direction @ SUN)) < 8.0
    # ambient: the solid-angle mean of the map
    assert np.all(light.ambient > 0.1) and np.all(light.ambient < 0.6)


def test_unseen_directions_are_filled_per_hemisphere():
    # one camera looking slightly down: it sees a band, nothing straight up or down
    camera, images = _camera_and_images([[1, 0, -0.2]], f=60.0)
    light = estimate_lighting(ArraySequence(images), camera, None, up=np.array([0, 0, 1.0]))
    env = light.environment
    assert np.isfinite(env).all()
    top, bottom = env[0].mean(axis=0), env[-1].mean(axis=0)
    # the gradient is bluer upwards, and the fill keeps that: above gets the seen-above mean
    assert top[2] > bottom[2]


def test_background_mask_keeps_objects_out():
    camera, images = _camera_and_images([[1, 0, 0.3]])
    masked = images.copy()
    masked[0, 30:60, 30:60] = [255, 0, 0]  # a red object
    bg = np.ones(masked.shape[:3], bool)
    bg[0, 30:60, 30:60] = False
    with_mask = estimate_lighting(ArraySequence(masked), camera, bg, up=np.array([0, 0, 1.0]))
    clean = estimate_lighting(ArraySequence(images), camera, None, up=np.array([0, 0, 1.0]))
    without = estimate_lighting(ArraySequence(masked), camera, None, up=np.array([0, 0, 1.0]))
    def red(light):  # the reddest bin: how much red exceeds green and blue there
        env = light.environment
        return float((env[..., 0] - env[..., 1:].max(axis=-1)).max())

    assert red(without) > 0.3 and red(with_mask) < red(clean) + 0.05


def test_no_background_gives_the_default_light():
    camera, images = _camera_and_images([[1, 0, 0]])
    light = estimate_lighting(ArraySequence(images), camera, np.zeros(images.shape[:3], bool))
    assert light.environment is None


def test_rotate_lighting_turns_map_and_sun():
    camera, images = _camera_and_images([[1, 0, 0.5], [0.35, 0.55, 1.0]])
    light = estimate_lighting(ArraySequence(images), camera, None, up=np.array([0, 0, 1.0]))
    a = np.radians(90)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    turned = rotate_lighting(light, R)
    assert np.allclose(turned.sun_direction, R @ light.sun_direction)
    # a quarter turn about +Z shifts the map by a quarter of its width
    assert np.allclose(turned.environment, np.roll(light.environment, light.environment.shape[1] // 4, axis=1))
    back = rotate_lighting(turned, R.T)
    assert np.allclose(back.environment, light.environment)


def test_equirect_round_trip_and_srgb():
    d = equirect_directions(64, 32).reshape(-1, 3)
    r, c = directions_to_equirect(d, 64, 32)
    assert np.array_equal(r * 64 + c, np.arange(64 * 32))
    assert srgb_to_linear(np.array([0.0, 1.0]))[1] == pytest.approx(1.0)
    assert srgb_to_linear(np.array([0.5]))[0] == pytest.approx(0.214, abs=1e-3)


def test_bad_inputs():
    camera, images = _camera_and_images([[1, 0, 0]])
    with pytest.raises(InputError, match="background_masks"):
        estimate_lighting(ArraySequence(images), camera, np.ones((1, 5, 5), bool))
