"""Scene editing: drop a new object into a reconstructed scene and simulate (paper appendix D).

    python examples/drop_object.py [SCENE_BUNDLE] [--height 0.3]
"""

import argparse
import os
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")  # headless machines: choose before mujoco is imported
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import trimesh

import ovow
from ovow.export.mjcf import body_names
from ovow.scene import Instance, Mesh, make_pose
from ovow.synth import SynthConfig, generate

parser = argparse.ArgumentParser()
parser.add_argument("scene", nargs="?", help="assembled scene bundle (ground at z = 0)")
parser.add_argument("--height", type=float, default=0.3, help="drop height above the scene, metres")
args = parser.parse_args()

if args.scene:
    scene = ovow.load(args.scene)
else:
    seq = generate(tempfile.mkdtemp() + "/seq", SynthConfig(seed=2, n_frames=4, size=128))
    scene = ovow.load(seq / "gt")

# a 6 cm cube above the tallest object, held at that pose for every frame of the video
lo, hi = scene.bounds(0)
box = trimesh.creation.box((0.06, 0.06, 0.06))
start = make_pose(t=[(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] + args.height])
cube = Instance(
    "dropped_cube_0",
    "static",
    Mesh(box.vertices, box.faces, vertex_colors=np.tile([230, 60, 40, 255], (len(box.vertices), 1))),
    np.repeat(start[None], scene.n_frames, axis=0),
    density=800.0,
)
edited = scene.with_instances([*scene.instances, cube])

model, data = ovow.load_mujoco(edited, collision="fast")
body = model.body(body_names(edited)["dropped_cube_0"]).id
for _ in range(int(2.0 / model.opt.timestep)):
    mujoco.mj_step(model, data)
z = data.xpos[body][2]
print(f"dropped from {start[2, 3]:.3f} m; after 2 s the cube rests at z = {z:.3f} m (top of the scene: {hi[2]:.3f} m)")
