"""``pipg synth``: simulate a headset capture of a synthetic patient (SIMULATION)."""

from __future__ import annotations

import argparse

from backend.commands.arg_types import non_negative_int
import time


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.capture import POSTURES

    p = sub.add_parser("synth", help="simulate a capture of a synthetic patient (labelled as simulation)")
    p.add_argument("--posture", choices=POSTURES, default="supine")
    p.add_argument("--seed", type=non_negative_int, default=0, help="the same seed gives the same patient and capture")
    p.add_argument("--out", required=True, help="output capture directory, or a path ending in .zip")
    p.add_argument("--preset", default="default", help="default (640x480, ~150k points) or small (fast)")
    p.add_argument("--no-priors", action="store_true", help="leave out the simulated mesh-recovery priors")
    p.add_argument("--overwrite", action="store_true", help="replace an existing capture at --out")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from backend.commands.progress_bar import ProgressBar
    from pipeline.capture import check_destination
    from pipeline.synthetic.generate import preset, synthesize, write_case

    check_destination(args.out, overwrite=args.overwrite)  # before the simulation, not after it
    config = preset(args.preset, posture=args.posture, seed=args.seed, with_priors=not args.no_priors)
    t0 = time.perf_counter()
    with ProgressBar(f"simulating {args.posture} (seed {args.seed})") as bar:
        case = synthesize(config, progress=bar)
    path = write_case(case, args.out, overwrite=args.overwrite)
    s = case.subject
    print(
        f"SIMULATION written to {path} in {time.perf_counter() - t0:.1f} s: {s.sex}, {s.height_m:.2f} m, "
        f"{s.mass_kg:.0f} kg (BMI {s.bmi:.1f}), {args.posture}; {len(case.capture.views)} views, "
        f"{len(case.capture.pointcloud)} points, {len(case.capture.priors)} priors; ground truth in gt/"
    )
    return 0
