"""Load a scene into MuJoCo and simulate on from any frame of the video.

    python examples/simulate_from_keyframe.py [SCENE_BUNDLE] [--frame 10] [--seconds 1]

Without a bundle, a small synthetic scene's ground truth is used.
"""

import argparse
import os
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")  # headless machines: choose before mujoco is imported
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import ovow
from ovow.export.mjcf import body_names
from ovow.synth import SynthConfig, generate

parser = argparse.ArgumentParser()
parser.add_argument("scene", nargs="?", help="scene bundle (from `ovow recon` or Scene.save)")
parser.add_argument("--frame", type=int, default=5)
parser.add_argument("--seconds", type=float, default=1.0)
args = parser.parse_args()

if args.scene:
    scene = ovow.load(args.scene)
else:
    seq = generate(tempfile.mkdtemp() + "/seq", SynthConfig(seed=1, motion="rigid", n_frames=12, size=160))
    scene = ovow.load(seq / "gt")

model, data = ovow.load_mujoco(scene, collision="fast")
bodies = body_names(scene)  # label -> MuJoCo body name
key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, f"frame_{args.frame:04d}")
mujoco.mj_resetDataKeyframe(model, data, key)  # poses and velocities of that video frame
mujoco.mj_forward(model, data)
start = {label: data.body(name).xpos.copy() for label, name in bodies.items()}
while data.time < args.frame / scene.fps + args.seconds:
    mujoco.mj_step(model, data)
for label, name in bodies.items():
    moved = np.linalg.norm(data.body(name).xpos - start[label])
    print(f"{label:<20} moved {moved * 100:6.2f} cm in {args.seconds:g} s from frame {args.frame}")
