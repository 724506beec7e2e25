"""``pipg register``: register the patient in a capture and propose the probe targets."""

from __future__ import annotations

import argparse

from backend.commands.arg_types import non_negative_int

#: The command's name and its line in ``pipg --help``, which lists it without running :func:`register`.
NAME = "register"
HELP = "register a capture: fitted body, skeleton and probe targets"


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.spec import MODES

    p = sub.add_parser(NAME, help=HELP)
    p.add_argument("capture", help="capture directory or .zip")
    p.add_argument("--out", required=True, help="result directory to write")
    p.add_argument("--mode", choices=MODES, default="full", help="the paper's ablation configurations (default: full)")
    p.add_argument("--priors", default="auto", help="auto (default), capture or pointcloud")
    p.add_argument("--body-model", default="anny", help="anny (default) or smplx")
    p.add_argument("--smplx-dir", default=None, help="folder of the SMPL-X model files (default: $PIPG_SMPLX_DIR)")
    p.add_argument(
        "--preset", default="paper", help="which planes each posture offers: paper (default), reachable, all"
    )
    p.add_argument("--evaluate", action="store_true", help="score against the capture's gt/ (simulated captures only)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing result at --out")
    p.add_argument(
        "--threads",
        type=non_negative_int,
        default=1,
        help="torch intra-op threads (default 1: on a busy 2-core machine more threads are far slower; "
        "0: torch's default)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from backend.commands.progress_bar import ProgressBar
    from pipeline.capture import load_capture
    from pipeline.errors import PipgError

    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        raise PipgError(f"{out} already exists (pass --overwrite to replace it)")
    capture = load_capture(args.capture)
    # Only now the registration (torch: seconds of imports), so that bad input is refused at once.
    from pipeline.registration import RegistrationConfig
    from pipeline.registration import register as run_registration

    config = RegistrationConfig(
        mode=args.mode,
        priors=args.priors,
        body_model=args.body_model,
        smplx_dir=args.smplx_dir,
        guidance_preset=args.preset,
    )
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    with ProgressBar(f"registering ({args.mode})") as bar:
        result = run_registration(capture, config, progress=bar)
    result.save(out, overwrite=args.overwrite)

    sim = " — SIMULATION" if result.simulation else ""
    print(f"registered {args.capture}{sim}: {result.body_model}, {result.posture}, {result.total_seconds:.2f} s")
    print("  stages: " + ", ".join(f"{k} {v:.2f} s" for k, v in result.timings.items()))
    q = result.quality
    if q is not None:
        terms = (
            f"visible surface {q['visible_distance_mm']:.0f} mm, scan {q['scan_distance_mm']:.0f} mm, "
            f"free-space violations {100 * q['free_space_violation']:.0f}%, support {q['support']}"
        )
        print(f"  quality: {'ok' if q['ok'] else 'LOW CONFIDENCE (targets need an audited override)'} ({terms})")
    for w in result.warnings:
        print(f"  warning: {w}")
    print(f"  {'plane':<18} {'position (m, W)':<26} on skin")
    for t in result.targets:
        x, y, z = t.position
        print(f"  {t.plane:<18} ({x:+.3f}, {y:+.3f}, {z:+.3f})   {'yes' if t.on_surface else 'NO (nearest surface)'}")
    if args.evaluate:
        _evaluate(args.capture, result)
    print(f"wrote {out}")
    return 0


def _evaluate(capture_path: str, result) -> None:
    import io

    import numpy as np

    from pipeline.body import PosedBody
    from pipeline.capture import read_ground_truth
    from pipeline.registration.evaluation import torso_surface_distance

    with np.load(io.BytesIO(read_ground_truth(capture_path, "body.npz"))) as z:
        truth = PosedBody(
            z["vertices"].astype(float), z["faces"].astype(np.int64), z["part_labels"], z["joints"].astype(float)
        )
    distance_mm = torso_surface_distance(result.body, truth) * 1000
    print(f"  torso surface distance to ground truth: {distance_mm:.1f} mm (simulation)")
