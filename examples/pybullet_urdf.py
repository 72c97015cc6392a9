"""Export URDF and load one URDF per object in pybullet (its floating joints would become fixed).

    python examples/pybullet_urdf.py [SCENE_BUNDLE]
"""

import argparse
import json
import tempfile
from pathlib import Path

import pybullet as p
from scipy.spatial.transform import Rotation

import ovow
from ovow.export import to_urdf
from ovow.synth import SynthConfig, generate

parser = argparse.ArgumentParser()
parser.add_argument("scene", nargs="?")
args = parser.parse_args()
work = Path(tempfile.mkdtemp())
if args.scene:
    scene = ovow.load(args.scene)
else:
    scene = ovow.load(generate(work / "seq", SynthConfig(seed=3, n_frames=4, size=128)) / "gt")

out = to_urdf(scene, work / "urdf", collision="fast").parent
names = json.loads((out / "export_report.json").read_text())["urdf"]["names"]

client = p.connect(p.DIRECT)
p.setGravity(0, 0, -9.81)
p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE))  # URDF has no ground: add one
bodies = {}
for inst in scene.instances:
    pose = inst.poses[0]
    quat = Rotation.from_matrix(pose[:3, :3]).as_quat()  # x, y, z, w like pybullet
    # pybullet places the link frame (not the centre of mass) with basePosition for URDFs
    bodies[inst.label] = p.loadURDF(
        str(out / f"{names[inst.label]}.urdf"), pose[:3, 3].tolist(), quat.tolist(), flags=p.URDF_USE_INERTIA_FROM_FILE
    )
for _ in range(240):
    p.stepSimulation()
for label, body in bodies.items():
    pos, _ = p.getBasePositionAndOrientation(body)
    mass = p.getDynamicsInfo(body, -1)[0]
    print(f"{label:<20} mass {mass:.3f} kg  centre of mass after 1 s at ({pos[0]:.3f}, {pos[1]:.3f}, {pos[2]:.3f})")
p.disconnect(client)
