"""``pipg import``: make a capture from a real scan, a point-cloud file or a recorded RGB-D sequence.

The module is named ``import_`` because ``import`` is a Python keyword; the
command is ``pipg import cloud|rgbd``. File formats, layouts and frames are in
docs/import.md.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

from backend.commands.arg_types import positive_int

_NEGATIVE = "write a leading minus with '=', e.g. --up=-y"


def _numbers(count: int, what: str):
    """argparse type: ``count`` comma-separated finite numbers."""

    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(x) for x in text.split(","))
        except ValueError:
            values = ()
        if len(values) != count or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected {what} ({count} comma-separated numbers), got {text!r}")
        return values

    return parse


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


#: The command's name and its line in ``pipg --help``, which lists it without running :func:`register`.
NAME = "import"
HELP = "make a capture from a real scan (point-cloud file or RGB-D sequence)"


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.io import DEFAULT_MAX_FRAMES, DEFAULT_VOXEL_M, UNITS, UP_AXES
    from pipeline.postures import POSTURES

    p = sub.add_parser(NAME, help=HELP)
    kinds = p.add_subparsers(dest="source", required=True, metavar="SOURCE")

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("--out", required=True, help="output capture directory, or a path ending in .zip")
        q.add_argument(
            "--up", choices=UP_AXES, default="+z", help=f"the input's axis that points up, made W's +z ({_NEGATIVE})"
        )
        q.add_argument("--posture-hint", choices=POSTURES, help="the patient's posture, if known")
        q.add_argument("--overwrite", action="store_true", help="replace an existing capture at --out")

    c = kinds.add_parser("cloud", help="a point-cloud file: .ply, .pcd, .xyz or .npz (a depth-only capture)")
    c.add_argument("file")
    common(c)
    c.add_argument("--units", choices=tuple(UNITS), default="m", help="the file's length unit")
    c.add_argument(
        "--sensor-origin",
        type=_numbers(3, "X,Y,Z"),
        metavar="X,Y,Z",
        help="where the scanner stood, in the file's frame and units (0,0,0 for a depth frame in its camera frame; "
        "--sensor-origin=-1,0,0 for a negative first value)",
    )
    c.set_defaults(func=run_cloud)

    r = kinds.add_parser("rgbd", help="a recorded RGB-D sequence: TUM RGB-D or the plain layout of docs/import.md")
    r.add_argument("dir")
    common(r)
    r.add_argument("--views", type=positive_int, default=8, help="colour frames kept as views, spread around the scene")
    r.add_argument(
        "--voxel", type=_positive_float, default=DEFAULT_VOXEL_M, help="voxel edge of the fused cloud, metres"
    )
    r.add_argument("--max-depth", type=_positive_float, metavar="M", help="ignore depth beyond M metres")
    r.add_argument(
        "--max-frames", type=positive_int, default=DEFAULT_MAX_FRAMES, help="fuse at most this many depth frames"
    )
    r.add_argument(
        "--intrinsics", type=_numbers(4, "fx,fy,cx,cy"), metavar="FX,FY,CX,CY", help="override the camera intrinsics"
    )
    r.set_defaults(func=run_rgbd)


def run_cloud(args: argparse.Namespace) -> int:
    from backend.commands.progress_bar import ProgressBar
    from pipeline.capture import check_destination, save_capture
    from pipeline.io import import_cloud

    check_destination(args.out, overwrite=args.overwrite)  # before reading, not after
    t0 = time.perf_counter()
    with ProgressBar(f"importing {Path(args.file).name}") as bar:
        capture = import_cloud(
            args.file,
            up=args.up,
            units=args.units,
            sensor_origin=args.sensor_origin,
            posture_hint=args.posture_hint,
            progress=bar,
        )
    path = save_capture(capture, args.out, overwrite=args.overwrite)
    pc = capture.pointcloud
    print(
        f"{path}: imported {len(pc)} points from {Path(args.file).name} in {time.perf_counter() - t0:.1f} s "
        f"({'with' if pc.colors is not None else 'without'} colours, "
        f"{'a sensor origin' if pc.sensor_origins is not None else 'no sensor origin'}, no views; "
        f"up {args.up}, units {args.units})"
    )
    return 0


def run_rgbd(args: argparse.Namespace) -> int:
    from backend.commands.progress_bar import ProgressBar
    from pipeline.capture import check_destination, save_capture
    from pipeline.io import import_rgbd

    check_destination(args.out, overwrite=args.overwrite)  # before fusing, not after
    t0 = time.perf_counter()
    with ProgressBar(f"importing {Path(args.dir).name}") as bar:
        capture = import_rgbd(
            args.dir,
            n_views=args.views,
            voxel=args.voxel,
            max_depth=args.max_depth,
            max_frames=args.max_frames,
            up=args.up,
            intrinsics=args.intrinsics,
            posture_hint=args.posture_hint,
            progress=bar,
        )
    path = save_capture(capture, args.out, overwrite=args.overwrite)
    m = capture.metadata
    skipped = f", {m['frames_skipped']} skipped (no colour or pose within 20 ms)" if m["frames_skipped"] else ""
    print(
        f"{path}: imported a {m['layout']} RGB-D sequence in {time.perf_counter() - t0:.1f} s: "
        f"{m['frames_fused']} of {m['frames']} frames fused{skipped} into {len(capture.pointcloud)} points "
        f"({m['voxel_m'] * 1000:g} mm voxels), {len(capture.views)} views"
    )
    return 0
