"""Reconstruct one of the real RGB-D tabletop frames, check it in MuJoCo, save a picture.

    python examples/real_tabletop.py [--scene 2] [-o OUT]
"""

import argparse
from pathlib import Path

import ovow
from ovow.preview import preview

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real-tabletop"

parser = argparse.ArgumentParser()
parser.add_argument("--scene", type=int, default=2, help="which of real-tabletop/scene0..5")
parser.add_argument("-o", "--out", default="real_tabletop_out")
args = parser.parse_args()
source = DATA / f"scene{args.scene}"
out = Path(args.out)

scene = ovow.reconstruct(source)  # one RGB-D frame: segmentation, meshes, assembly on the table
scene.save(out / "scene")
print(scene.summary())
report = ovow.verify(scene)
print(report.table())
print(preview(scene, out / "preview.png", sequence=ovow.open_sequence(source), n_frames=1))
