"""Build a small paired dataset: generated RGB-D videos with their ground-truth 4D scenes and
ovow's reconstruction of each, indexed in one JSON file.

    python examples/make_dataset.py -o DATASET --seeds 0:3 [--frames 24] [--size 256]
"""

import argparse
import json
from pathlib import Path

import ovow
from ovow.bench.metrics import evaluate
from ovow.synth import SynthConfig, generate

parser = argparse.ArgumentParser()
parser.add_argument("-o", "--out", required=True)
parser.add_argument("--seeds", default="0:3", help="a:b, seeds a..b-1")
parser.add_argument("--frames", type=int, default=24)
parser.add_argument("--size", type=int, default=256)
args = parser.parse_args()
out = Path(args.out)
first, last = (int(x) for x in args.seeds.split(":"))

index = []
for seed in range(first, last):
    motion = ("static", "rigid")[seed % 2]
    video = generate(out / f"{seed:05d}", SynthConfig(seed=seed, motion=motion, n_frames=args.frames, size=args.size))
    gt = ovow.load(video / "gt")
    recon = ovow.reconstruct(video)
    recon.save(video / "recon")
    scores = evaluate(gt, recon)
    index.append({"seed": seed, "motion": motion, "video": str(video), "gt": str(video / "gt"),
                  "recon": str(video / "recon"), "object_iou": scores.get("object_iou")})
    print(f"seed {seed}: {motion}, {len(gt.instances)} objects, Object-IoU {scores.get('object_iou', float('nan')):.3f}")
(out / "index.json").write_text(json.dumps(index, indent=2) + "\n")
print(f"wrote {len(index)} pairs to {out / 'index.json'}")
