"""Export USD and read an object's trajectory back with pxr.

    python examples/read_usd.py [SCENE_BUNDLE]
"""

import argparse
import tempfile
from pathlib import Path

from pxr import Usd, UsdGeom

import ovow
from ovow.export import to_usd
from ovow.synth import SynthConfig, generate

parser = argparse.ArgumentParser()
parser.add_argument("scene", nargs="?")
args = parser.parse_args()
work = Path(tempfile.mkdtemp())
if args.scene:
    scene = ovow.load(args.scene)
else:
    scene = ovow.load(generate(work / "seq", SynthConfig(seed=4, motion="rigid", n_frames=10, size=128)) / "gt")

stage = Usd.Stage.Open(str(to_usd(scene, work / "usd", collision="fast")))
print(f"{stage.GetEndTimeCode() + 1:.0f} frames at {stage.GetTimeCodesPerSecond():g} fps, up axis {UsdGeom.GetStageUpAxis(stage)}")
for prim in stage.GetPrimAtPath("/World").GetChildren():
    motion = prim.GetAttribute("ovow:motion")
    if not motion:
        continue  # the camera, lights, ground, physics scene
    xform = UsdGeom.Xformable(prim)
    print(f"{prim.GetAttribute('ovow:label').Get()} ({motion.Get()}):")
    for t in range(0, int(stage.GetEndTimeCode()) + 1, 3):
        x, y, z = xform.ComputeLocalToWorldTransform(Usd.TimeCode(t)).ExtractTranslation()
        print(f"  frame {t:3d}: ({x:+.3f}, {y:+.3f}, {z:+.3f}) m")
