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


def _run_bench(args) -> int:
    from ovow.bench.runner import BenchConfig, run_bench

    config = BenchConfig(
        suite=args.suite,
        method=args.method,
        n_scenes=args.scenes,
        seeds=args.seeds,
        data=None if args.data is None else Path(args.data),
        out=Path(args.out),
        masks=args.masks,
        verify=args.verify,
    )
    result = run_bench(config)
    print(result.table())
    failed = [r for r in result.records if r.get("status") != "ok"]
    for record in failed:
        print(f"failed: {record['scene']} ({record.get('stage')}): {record.get('error')}")
    print(f"results: {result.folder / 'results.json'}, {result.folder / 'scenes.csv'}, {result.folder / 'summary.csv'}")
    return 0


def _add_bench(sub) -> None:
    from ovow.bench.methods import METHODS
    from ovow.bench.runner import SUITES

    p = sub.add_parser("bench", help="score a method against ground truth over a suite of scenes (paper Tab. 1/2)")
    p.add_argument("--suite", choices=list(SUITES), default="quick",
                   help="quick: 10 small scenes; 3d: 120 static; 4d: 120 rigid (paper); deformable (default: quick)")
    p.add_argument("--method", choices=list(METHODS), default="ovow",
                   help="ovow: the pipeline; gt-noise: noisy ground truth; hull-baseline: the trivial floor")
    p.add_argument("--scenes", type=int, metavar="N", help="score the first N scenes of the suite (or of --data)")
    p.add_argument("--seeds", type=_parse_seeds, metavar="A:B", help="scene seeds A..B-1 (or a list 1,4,7)")
    p.add_argument("--data", metavar="DIR", help="a folder of sequences, each with a gt/ bundle, instead of a suite")
    p.add_argument("--out", metavar="DIR", default="bench_out", help="output folder (default ./bench_out)")
    p.add_argument("--masks", choices=["gt", "none"], default="gt", help="give methods the input's instance masks")
    p.add_argument("--verify", action="store_true", help="also step each result in MuJoCo (simulation stability)")
    p.set_defaults(func=_run_bench)


# --------------------------------------------------------------------------- export


def _scene_from_input(path, args):
    """A scene bundle as is, or a video / RGB-D input reconstructed and assembled first."""
    from ovow.io.bundle import is_bundle

    if is_bundle(path):
        from ovow import load

        return load(path)
    from ovow import assemble, reconstruct

    return assemble(reconstruct(_open_input(path, args)))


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
    p.add_argument("--frames", help="a:b:step, the same selection as for recon")
    p.add_argument("-n", type=int, default=4, help="frames on a PNG contact sheet (default 4)")
    _add_input_options(p)
    p.set_defaults(func=_run_preview)


_COMMANDS = [_add_inspect, _add_preview, _add_bench, _add_export]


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
