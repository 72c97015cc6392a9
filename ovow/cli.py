"""The ``ovow`` command. The only place that prints for the user and chooses exit codes.

Exit codes: 0 success, 2 bad input (an :class:`OvowError`), 1 internal failure.
Each subcommand is one ``_add_<name>`` function that registers its parser; the work
itself lives in the library.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from ovow import __version__
from ovow.errors import OvowError

# --------------------------------------------------------------------------- inspect


def _run_inspect(args) -> int:
    from ovow.io.bundle import is_bundle

    path = Path(args.path)
    if is_bundle(path):
        from ovow import load

        print(load(path).summary())
    else:
        from ovow.io.inspect import describe_sequence

        print(describe_sequence(_open_input(args.path, args)))
    return 0


def _add_inspect(sub) -> None:
    p = sub.add_parser("inspect", help="summarise a scene bundle or an input sequence")
    p.add_argument("path", help="scene bundle folder, RGB-D folder, TUM folder, video file or image(s)")
    _add_input_options(p)
    p.set_defaults(func=_run_inspect)


def _add_input_options(p) -> None:
    """Options every command that reads an input sequence accepts."""
    p.add_argument(
        "--intrinsics",
        metavar="fx,fy,cx,cy|cam_K.txt",
        help="camera intrinsics when the input has no cam_K.txt",
    )
    p.add_argument("--depth-scale", type=float, metavar="S", help="metres per depth unit (default 0.001, TUM 1/5000)")
    p.add_argument("--masks", metavar="DIR", help="folder of instance-id mask PNGs to use instead of INPUT/masks")
    p.add_argument("--frames", metavar="A:B:STEP", help="use only these frames, e.g. 0:100:2")


def _open_input(path, args):
    """The input sequence at ``path`` opened with the options of :func:`_add_input_options`."""
    from ovow.io.sequence import open_sequence

    return open_sequence(
        path, intrinsics=args.intrinsics, depth_scale=args.depth_scale, masks=args.masks, frames=args.frames
    )


# --------------------------------------------------------------------------- bench


def _parse_seeds(text: str) -> tuple[int, ...]:
    """``"a:b"`` -> seeds a .. b-1; ``"3"`` -> (3,); ``"1,4,7"`` -> (1, 4, 7)."""
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            return tuple(range(int(a or 0), int(b)))
        return tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds wants a:b (e.g. 0:10) or a list (1,4,7), got {text!r}") from None


def _parse_methods(text: str) -> tuple[str, ...]:
    from ovow.bench.methods import METHODS

    names = tuple(name.strip() for name in text.split(",") if name.strip())
    unknown = [name for name in names if name not in METHODS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown method(s) {unknown or [text]}; choose from {', '.join(METHODS)}")
    return names


def _run_bench(args) -> int:
    from ovow.bench.runner import BenchConfig, format_comparison, run_bench

    results = []
    for method in args.method:
        config = BenchConfig(
            suite=args.suite,
            method=method,
            n_scenes=args.scenes,
            seeds=args.seeds,
            data=None if args.data is None else Path(args.data),
            out=Path(args.out),
            masks=args.masks,
            verify=args.verify,
        )
        result = run_bench(config)
        results.append(result)
        print(result.table())
        for record in result.records:
            if record.get("status") != "ok":
                print(f"failed: {record['scene']} ({record.get('stage')}): {record.get('error')}")
        print(f"results: {result.folder / 'results.json'}, {result.folder / 'scenes.csv'}, "
              f"{result.folder / 'summary.csv'}\n")
    if len(results) > 1:
        print(format_comparison(results))
    return 0


def _add_bench(sub) -> None:
    from ovow.bench.methods import METHODS
    from ovow.bench.runner import SUITES

    p = sub.add_parser("bench", help="score a method against ground truth over a suite of scenes (paper Tab. 1/2)")
    p.add_argument("--suite", choices=list(SUITES), default="quick",
                   help="quick: 10 small scenes; 3d: 120 static; 4d: 120 rigid (paper); deformable (default: quick)")
    p.add_argument("--method", type=_parse_methods, default=("ovow",), metavar="|".join(METHODS),
                   help="ovow: the pipeline; gt-noise: noisy ground truth; hull-baseline: the trivial floor; "
                   "several, comma-separated, are run one after the other and compared (e.g. ovow,hull-baseline)")
    p.add_argument("--scenes", type=int, metavar="N", help="score the first N scenes of the suite (or of --data)")
    p.add_argument("--seeds", type=_parse_seeds, metavar="A:B", help="scene seeds A..B-1 (or a list 1,4,7)")
    p.add_argument("--data", metavar="DIR", help="a folder of sequences, each with a gt/ bundle, instead of a suite")
    p.add_argument("--out", metavar="DIR", default="bench_out", help="output folder (default ./bench_out)")
    p.add_argument("--masks", choices=["gt", "none"], default="gt", help="give methods the input's instance masks")
    p.add_argument("--verify", action="store_true", help="also step each result in MuJoCo (simulation stability)")
    p.set_defaults(func=_run_bench)


# --------------------------------------------------------------------------- export


def _scene_from_input(path, args):
    """A scene bundle as is, or a video / RGB-D input reconstructed (and assembled, the pipeline's default) first."""
    from ovow.io.bundle import is_bundle

    if is_bundle(path):
        from ovow import load

        return load(path)
    from ovow.recon.pipeline import reconstruct

    return reconstruct(
        path, intrinsics=args.intrinsics, depth_scale=args.depth_scale, masks=args.masks, frames=args.frames
    )


def _run_export(args) -> int:
    from ovow.export import export
    from ovow.export.collision import with_timeout

    scene = _scene_from_input(Path(args.input), args)
    collision = args.collision if args.collision_timeout is None else with_timeout(args.collision, args.collision_timeout)
    cache = False if args.no_cache else (Path(args.cache) if args.cache else None)
    report = export(
        scene,
        Path(args.output),
        args.format,
        frame=args.frame,
        fix_static=args.fix_static,
        collision=collision,
        cache_dir=cache,
        workers=args.workers,
    )
    for fmt, path in report["paths"].items():
        print(f"{fmt}: {path}")
    for label, info in report["collision"]["objects"].items():
        note = f" (fallback: {info['fallback_reason']})" if info["fallback_reason"] else ""
        cached = ", cached" if info["cached"] else ""
        print(f"  {label}: {info['n_hulls']} hull(s) by {info['method']} in {info['seconds']:.2f} s{cached}{note}")
    for fmt in report["format"]:
        for warning in report[fmt].get("warnings", []):
            print(f"warning ({fmt}): {warning}")
    seconds = ", ".join(f"{k} {v:.2f} s" for k, v in report["seconds"].items())
    print(f"report: {Path(args.output) / 'export_report.json'} ({seconds})")
    return 0


def _add_export(sub) -> None:
    from ovow.export.collision import PRESETS

    p = sub.add_parser("export", help="write a scene as MJCF / URDF / USD (collision hulls shared and cached)")
    p.add_argument("input", help="scene bundle, or a video / RGB-D input (then recon + assemble run first)")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="output folder (must not exist, or be empty)")
    p.add_argument("--format", default="all", help="mjcf, urdf, usd, all, or a comma list (default all)")
    p.add_argument("--frame", type=int, default=0, metavar="T",
                   help="video frame for MJCF's default state and the URDF poses (default 0; keyframes hold all)")
    p.add_argument("--collision", choices=list(PRESETS), default="default",
                   help="convex decomposition quality: hull (one convex hull), fast, default, fine")
    p.add_argument("--collision-timeout", type=float, metavar="S",
                   help="seconds per object before falling back to its convex hull (default: the preset's)")
    p.add_argument("--fix-static", action="store_true", help="weld objects that were static in the video")
    p.add_argument("--cache", metavar="DIR", help="hull cache folder (default $OVOW_CACHE/hulls or ~/.cache/ovow/hulls)")
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the hull cache")
    p.add_argument("--workers", type=int, metavar="N", help="processes for the decomposition (default: all cores)")
    _add_input_options(p)
    p.set_defaults(func=_run_export)


# --------------------------------------------------------------------------- preview


def _run_preview(args) -> int:
    from ovow import load
    from ovow.preview import preview

    scene = load(args.scene)
    sequence = None
    if args.input:
        from ovow.io.sequence import open_sequence

        sequence = open_sequence(args.input, intrinsics=args.intrinsics, depth_scale=args.depth_scale, frames=args.frames)
    out = args.output or str(Path(args.scene) / "preview.png")
    print(preview(scene, out, sequence=sequence, n_frames=args.n))
    return 0


def _add_preview(sub) -> None:
    p = sub.add_parser("preview", help="render a scene from its input cameras beside the input frames (PNG or MP4)")
    p.add_argument("scene", help="scene bundle folder")
    p.add_argument("-o", "--output", help="out.png (contact sheet) or out.mp4 (default SCENE/preview.png)")
    p.add_argument("--input", help="the input sequence the scene came from (its frames go on the left)")
    p.add_argument("-n", type=int, default=4, help="frames on a PNG contact sheet (default 4)")
    _add_input_options(p)
    p.set_defaults(func=_run_preview)


# --------------------------------------------------------------------------- synth


def _run_synth(args) -> int:
    import json

    from ovow.synth import SynthConfig, generate
    from ovow.synth.config import parse_range

    config = SynthConfig(
        seed=args.seed, motion=args.motion, n_frames=args.frames, size=args.size, n_objects=parse_range(args.objects),
        layout=args.layout, assets=args.assets, camera=args.camera, fov=args.fov, distance=args.distance,
        elevation=args.elevation, arc_degrees=args.arc, deformable=args.deformable, shadows=args.shadows,
        multisample=args.multisample, textures=not args.plain,
    )
    out = generate(args.output, config)
    meta = json.loads((out / "meta.json").read_text())
    labels = ", ".join(f"{k}={v}" for k, v in meta["instances"].items())
    print(f"wrote {config.n_frames} frames ({config.size}x{config.size}) to {out}; ground truth in {out / 'gt'}")
    print(f"mask ids: {labels}")
    return 0


def _add_synth(sub) -> None:
    from ovow.synth.config import CAMERAS, DEFORMABLES, LAYOUTS, MOTIONS

    p = sub.add_parser("synth", help="render a synthetic RGB-D video with exact ground truth (DIR/gt)")
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder (must not exist or be empty)")
    p.add_argument("--seed", type=int, default=0, help="random seed; the same seed writes the same files (default 0)")
    p.add_argument("--motion", choices=MOTIONS, default="static", help="static | rigid movers | a deformable flex")
    p.add_argument("--frames", type=int, default=108, help="frames to record (default 108)")
    p.add_argument("--size", type=int, default=512, help="image width and height in pixels (default 512)")
    p.add_argument("--objects", default="3-5", metavar="N|A-B", help="objects per scene, a number or a range (default 3-5)")
    p.add_argument("--layout", choices=LAYOUTS, default="spread", help="how objects are arranged (default spread)")
    p.add_argument("--assets", metavar="DIR", help="folder of watertight meshes to use instead of the built-in shapes")
    p.add_argument("--camera", choices=CAMERAS, default="static", help="static, or orbiting on an arc (default static)")
    p.add_argument("--arc", type=float, default=60.0, metavar="DEG", help="azimuth an arc camera sweeps (default 60)")
    p.add_argument("--fov", type=float, default=45.0, help="vertical field of view in degrees (default 45)")
    p.add_argument("--distance", type=float, help="camera distance in metres (default: frame the whole scene)")
    p.add_argument("--elevation", type=float, default=35.0, help="camera elevation in degrees (default 35)")
    p.add_argument("--deformable", choices=DEFORMABLES, help="soft object for --motion deformable (default: drawn)")
    p.add_argument("--shadows", action="store_true", help="render shadows (slower)")
    p.add_argument("--multisample", action="store_true", help="anti-alias RGB (slower)")
    p.add_argument("--plain", action="store_true", help="plain object colours, without the procedural pattern")
    p.set_defaults(func=_run_synth)


# --------------------------------------------------------------------------- recon, backends


def _timing_table(timings: dict, n_frames: int) -> str:
    """Per-stage seconds as an aligned table, with the share of the total and seconds per frame."""
    total = timings.get("total") or sum(timings.values()) or 1.0
    rows = [(k, v) for k, v in timings.items() if k != "total"]
    lines = [f"  {'stage':<10} {'seconds':>8} {'share':>6}"]
    lines += [f"  {k:<10} {v:8.2f} {100 * v / total:5.1f}%" for k, v in rows]
    lines.append(f"  {'total':<10} {total:8.2f}   ({total / max(n_frames, 1):.3f} s/frame, {n_frames} frames)")
    if sum(v for _, v in rows) > total:
        lines.append("  (per-object stages are summed over objects, which are built in parallel: shares add up to over 100 %)")
    return "\n".join(lines)


def _run_recon(args) -> int:
    from ovow.recon.backends import parse_backend_options
    from ovow.recon.pipeline import reconstruct

    scene = reconstruct(
        args.input,
        intrinsics=args.intrinsics,
        depth_scale=args.depth_scale,
        masks=args.masks,
        frames=args.frames,
        backends=parse_backend_options(args.backend),
        assemble=not args.no_assemble,
        cache=not args.no_cache,
    )
    scene.save(args.output)
    recon = scene.meta["recon"]
    cam = recon["camera"]
    motion = "static" if cam["static"] else f"moving ({len(cam['keyframes'])} keyframes)"
    cached = ", from cache" if recon.get("cache") == "hit" else ""
    print(f"{len(scene.instances)} object(s), {scene.n_frames} frame(s), camera {motion}{cached}")
    for inst in scene.instances:
        print(f"  {inst.label:<24} {str(inst.motion):<10} {len(inst.mesh.vertices):>6} vertices  {inst.description}")
    for warning in recon.get("warnings", []):
        print(f"warning: {warning}")
    print(_timing_table(dict(recon["timings"]), scene.n_frames))
    print(f"scene bundle: {args.output}")
    return 0


def _add_recon(sub) -> None:
    p = sub.add_parser("recon", help="RGB-D video / frame -> scene bundle (camera, objects, meshes, poses, motion)")
    p.add_argument("input", help="RGB-D folder (rgb/ depth/ cam_K.txt), TUM folder, or a single RGB-D frame folder")
    p.add_argument("-o", "--output", required=True, metavar="SCENE", help="scene bundle folder to write")
    p.add_argument("--backend", action="append", metavar="STAGE=NAME",
                   help="use another backend for a stage, e.g. segment=geometric (see `ovow backends`); repeatable")
    p.add_argument("--no-assemble", action="store_true", help="skip physics assembly (world stays camera 0's frame)")
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the recon cache ($OVOW_CACHE/recon)")
    _add_input_options(p)
    p.set_defaults(func=_run_recon)


def _run_backends(args) -> int:
    from ovow.recon.backends import list_backends

    rows = list_backends()
    for row in rows:
        state = "installed" if row["installed"] else "not installed"
        default = " (default)" if row["default"] else ""
        print(f"{row['stage']:<9} {row['name']:<15} {state:<14}{default:<10} {row['summary']}")
        if not row["installed"] and row["install"]:
            print(f"{'':<25}install: {row['install']}")
    return 0


def _add_backends(sub) -> None:
    p = sub.add_parser("backends", help="list the backends of every reconstruction stage, installed or not")
    p.set_defaults(func=_run_backends)


# --------------------------------------------------------------------------- assemble / verify


def _add_config_options(p, cls) -> None:
    """One ``--field-name`` option per field of a config dataclass; help from the field docstrings."""
    import dataclasses

    from ovow.physics.config import field_docs

    docs = field_docs(cls)
    group = p.add_argument_group(f"{cls.__name__} options (documented in ovow.physics.config)")
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        help_ = f"{docs.get(f.name, '')} (default {f.default})".replace("%", "%%")
        if isinstance(f.default, bool):
            group.add_argument(flag, dest=f"cfg_{f.name}", action=argparse.BooleanOptionalAction, default=None, help=help_)
        else:
            group.add_argument(flag, dest=f"cfg_{f.name}", type=type(f.default), default=None, metavar="X", help=help_)


def _config_overrides(args) -> dict:
    return {k.removeprefix("cfg_"): v for k, v in vars(args).items() if k.startswith("cfg_") and v is not None}


def _run_assemble(args) -> int:
    from ovow import load
    from ovow.physics.assemble import assemble, load_cloud

    cloud = load_cloud(args.cloud) if args.cloud else None
    scene = assemble(load(args.scene), cloud=cloud, **_config_overrides(args))
    out = Path(args.output or args.scene)
    scene.save(out)
    info = scene.meta["assembly"]
    ground = info["ground"]
    print(f"ground from {ground['source']}: tilted {ground['tilt_deg']:.2f} deg, now z = 0 (+Z up)")
    for label, rec in info["objects"].items():
        # below 0.05 mm a correction is rounding, not worth a line
        moved = f"lifted {100 * rec['lift_m']:.2f} cm" if rec["lift_m"] >= 5e-5 else ""
        if rec["drop_m"] >= 5e-5:
            moved += (", " if moved else "") + f"dropped {100 * rec['drop_m']:.2f} cm"
        print(f"  {label}: on {rec['support']}{', ' + moved if moved else ', unchanged'}")
    print(f"scene: {out}")
    return 0


def _add_assemble(sub) -> None:
    from ovow.physics.config import AssemblyConfig

    p = sub.add_parser("assemble", help="physics-grounded assembly: ground plane z = 0, contact, stacking (stage 4)")
    p.add_argument("scene", help="scene bundle folder")
    p.add_argument("-o", "--output", metavar="SCENE2", help="output bundle (default: replace SCENE)")
    p.add_argument("--cloud", metavar="FILE", help="scene point cloud with the ground (.npy (N, 3), .ply, .pcd, .xyz)")
    _add_config_options(p, AssemblyConfig)
    p.set_defaults(func=_run_assemble)


def _run_verify(args) -> int:
    from ovow import load
    from ovow.io.atomic import atomic_file
    from ovow.physics.verify import verify

    cache = False if args.no_cache else (Path(args.cache) if args.cache else None)
    report = verify(
        load(args.scene),
        frame=args.frame,
        seconds=args.seconds,
        fix_static=args.fix_static,
        collision=args.collision,
        cache_dir=cache,
        video=args.video,
        **_config_overrides(args),
    )
    print(report.table())
    if args.json:
        with atomic_file(args.json) as tmp:
            tmp.write_text(report.to_json())
        print(f"report: {args.json}")
    if args.video:
        print(f"video: {args.video}")
    return 0  # an unstable scene is a result, not an error


def _add_verify(sub) -> None:
    from ovow.export.collision import PRESETS
    from ovow.physics.config import VerifyConfig

    p = sub.add_parser("verify", help="step the scene in MuJoCo and report stability and validity")
    p.add_argument("scene", help="scene bundle folder")
    p.add_argument("--json", metavar="FILE", help="also write the report as JSON (top-level key 'stable')")
    p.add_argument("--frame", type=int, default=0, metavar="T", help="video frame to start from, at rest (default 0)")
    p.add_argument("--seconds", type=float, default=2.0, metavar="S", help="simulated time (default 2)")
    p.add_argument("--fix-static", action="store_true", help="weld static objects (for comparison; default: all free)")
    p.add_argument("--collision", choices=list(PRESETS), default="default", help="collision hull preset (as for export)")
    p.add_argument("--video", metavar="OUT", help="render the run offscreen: OUT.mp4, or a folder for PNG frames")
    p.add_argument("--cache", metavar="DIR", help="hull cache folder (default $OVOW_CACHE/hulls or ~/.cache/ovow/hulls)")
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the hull cache")
    _add_config_options(p, VerifyConfig)
    p.set_defaults(func=_run_verify)


# --------------------------------------------------------------------------- demo


def _run_demo(args) -> int:
    from ovow.demo import DemoConfig, run_demo

    result = run_demo(args.output, DemoConfig(seed=args.seed))
    print(result.summary())
    return 0


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="the whole pipeline on a generated scene: synth, recon, verify, export, preview")
    p.add_argument("-o", "--output", default="ovow_demo", help="new folder for everything the demo writes (default ovow_demo)")
    p.add_argument("--seed", type=int, default=7, help="seed of the generated scene")
    p.set_defaults(func=_run_demo)


_COMMANDS = [_add_demo, _add_inspect, _add_preview, _add_bench, _add_export, _add_synth, _add_recon, _add_backends, _add_assemble, _add_verify]


# --------------------------------------------------------------------------- entry point


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ovow",
        description="Turn a video of a real scene into a simulation-ready 4D scene (MJCF, URDF, USD).",
    )
    parser.add_argument("--version", action="version", version=f"ovow {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in _COMMANDS:
        add(sub)
    return parser


def _one_line(message: str) -> str:
    """Multi-line messages (lists of validation problems) joined into one line for stderr."""
    lines = [line.strip() for line in message.splitlines() if line.strip()]
    if len(lines) <= 1:
        return message.strip()
    return lines[0] + " " + "; ".join(line.removeprefix("- ") for line in lines[1:])


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except OvowError as exc:
        print(f"ovow {args.command}: error: {_one_line(str(exc))}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"ovow {args.command}: interrupted; nothing was written at the output path", file=sys.stderr)
        return 130
    except Exception as exc:  # an internal failure: say so and how to report it
        if args.verbose >= 2:
            raise
        print(
            f"ovow {args.command}: internal error: {type(exc).__name__}: {exc} "
            "(run again with -vv for the traceback and report it)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
