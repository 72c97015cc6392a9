"""Synthetic scenes with exact ground truth, rendered with MuJoCo (benchmarks, tests, data).

>>> from ovow.synth import SynthConfig, generate
>>> generate("seq", SynthConfig(seed=3, motion="rigid"))     # seq/rgb, depth, masks, cam_K.txt, meta.json, gt/

Lower level: :func:`compose` builds the ground-truth :class:`~ovow.Scene` (settled, all
frames), :func:`render` films any scene into an RGB-D folder. :func:`toy_scene` is an
instant analytic scene for unit tests that need no rendering.
"""

from __future__ import annotations

from pathlib import Path

from ovow.synth.compose import compose
from ovow.synth.config import SynthConfig
from ovow.synth.render import render
from ovow.synth.toy import toy_scene

__all__ = ["SynthConfig", "compose", "generate", "render", "toy_scene"]


def generate(out_dir, config: SynthConfig | None = None) -> Path:
    """Compose a scene and render it: ``out_dir`` gets the RGB-D sequence and its ground truth in ``gt/``.

    Deterministic: the same ``config`` (seed included) writes the same bytes on the same machine.
    """
    config = config or SynthConfig()
    scene = compose(config)
    return render(scene, out_dir, shadows=config.shadows, multisample=config.multisample, textures=config.textures)
