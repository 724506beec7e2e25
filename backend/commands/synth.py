"""``pipg synth``: simulate a headset capture of a synthetic patient (SIMULATION)."""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

from backend.commands.arg_types import non_negative_int


def _clutter(text: str) -> tuple[str, ...]:
    """``none``, ``all`` or a comma-separated list of clutter items."""
    from pipeline.synthetic.scene import CLUTTER_ITEMS

    if text == "none":
        return ()
    if text == "all":
        return CLUTTER_ITEMS
    items = tuple(dict.fromkeys(t.strip() for t in text.split(",") if t.strip()))
    unknown = [t for t in items if t not in CLUTTER_ITEMS]
    if unknown or not items:
        raise argparse.ArgumentTypeError(f"expected none, all or a list of {','.join(CLUTTER_ITEMS)}, got {text!r}")
    return items


def _angle(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected degrees, got {text!r}") from None
    if not 10.0 <= value <= 75.0:
        raise argparse.ArgumentTypeError(f"expected a trunk elevation from 10 to 75 degrees, got {value:g}")
    return value


#: The command's name and its line in ``pipg --help``, which lists it without running :func:`register`.
NAME = "synth"
HELP = "simulate a capture of a synthetic patient (labelled as simulation)"


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.capture import POSTURES
    from pipeline.synthetic.headset import VIEW_MODES, VIEW_SIDES

    p = sub.add_parser(NAME, help=HELP)
    p.add_argument(
        "--posture",
        choices=POSTURES,
        default="supine",
        help="seated: on a chair beside the bed; standing: on the floor beside it",
    )
    p.add_argument("--seed", type=non_negative_int, default=0, help="the same seed gives the same patient and capture")
    p.add_argument("--out", required=True, help="output capture directory, or a path ending in .zip")
    p.add_argument("--preset", default="default", help="default (640x480, ~150k points) or small (fast)")
    p.add_argument("--no-priors", action="store_true", help="leave out the simulated mesh-recovery priors")
    p.add_argument("--overwrite", action="store_true", help="replace an existing capture at --out")
    scene = p.add_argument_group("harder scenes (docs/simulator.md)")
    scene.add_argument(
        "--views",
        choices=VIEW_MODES,
        default="headset",
        help="headset: 8 views on a 140° arc (default); one-sided: the same on a 100° arc; "
        "tripod: one depth+RGB camera 2-3 m away",
    )
    scene.add_argument(
        "--view-side",
        choices=VIEW_SIDES,
        default="front",
        help="front: the side the chest faces (default); back: the other side",
    )
    scene.add_argument(
        "--clutter",
        type=_clutter,
        default=(),
        metavar="none|all|ITEM,...",
        help="table, chair, monitor, person (a bystander), blanket (over the legs); default none",
    )
    scene.add_argument("--no-bed", action="store_true", help="seated or standing: leave the empty bed out of the room")
    scene.add_argument(
        "--trunk-angle",
        type=_angle,
        default=None,
        metavar="DEG",
        help="semi_recumbent: the trunk's elevation, the bed's back section raised under it "
        "(default: drawn from 30-60°)",
    )
    p.set_defaults(func=run)


def synth_config(args: argparse.Namespace):
    """The :class:`~pipeline.synthetic.generate.SynthConfig` the options ask for."""
    from pipeline.errors import PipgError
    from pipeline.postures import SUPPORTS
    from pipeline.synthetic.generate import preset

    if args.no_bed and SUPPORTS[args.posture] == "bed":
        raise PipgError(f"--no-bed needs a patient off the bed (seated or standing), not {args.posture}")
    if args.trunk_angle is not None and args.posture != "semi_recumbent":
        raise PipgError(f"--trunk-angle applies to semi_recumbent only, not {args.posture}")
    config = preset(args.preset, posture=args.posture, seed=args.seed, with_priors=not args.no_priors)
    scene = replace(config.scene, clutter=tuple(args.clutter), bed=not args.no_bed)
    if args.trunk_angle is not None:
        scene = replace(scene, trunk_elevation_deg=(args.trunk_angle, args.trunk_angle))
    trajectory = replace(config.trajectory, mode=args.views, side=args.view_side)
    return replace(config, scene=scene, trajectory=trajectory)


def run(args: argparse.Namespace) -> int:
    from backend.commands.progress_bar import ProgressBar
    from pipeline.capture import check_destination

    check_destination(args.out, overwrite=args.overwrite)  # before the simulation, and its seconds of imports
    from pipeline.synthetic.generate import synthesize, write_case

    config = synth_config(args)
    t0 = time.perf_counter()
    with ProgressBar(f"simulating {args.posture} (seed {args.seed})") as bar:
        case = synthesize(config, progress=bar)
    path = write_case(case, args.out, overwrite=args.overwrite)
    s = case.subject
    extras = [f"on the {case.scene.support['type']}"]
    if args.views != "headset":
        extras.append(f"{args.views} views")
    if case.scene.items:
        extras.append("clutter: " + ",".join(i["item"] for i in case.scene.items))
    print(
        f"SIMULATION written to {path} in {time.perf_counter() - t0:.1f} s: {s.sex}, {s.height_m:.2f} m, "
        f"{s.mass_kg:.0f} kg (BMI {s.bmi:.1f}), {args.posture} ({'; '.join(extras)}); {len(case.capture.views)} views, "
        f"{len(case.capture.pointcloud)} points, {len(case.capture.priors)} priors; ground truth in gt/"
    )
    return 0
