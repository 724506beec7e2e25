"""``pipg bench``: the paper's Table 1 and Table 2 on a synthetic cohort, with runtime and memory (SIMULATION);
``pipg bench real --data DIR``: the registration on real depth scans of people (REAL DATA)."""

from __future__ import annotations

import argparse

from backend.commands.arg_types import non_negative_int, positive_int

#: ``--quick``: subjects and simulator preset (explicit --n / --preset win).
QUICK_SUBJECTS = 2
QUICK_PRESET = "small"
DEFAULT_OUT = "bench-report"


#: The command's name and its line in ``pipg --help``, which lists it without running :func:`register`.
NAME = "bench"
HELP = "benchmark on a synthetic cohort: the paper's Table 1 and 2, runtime, memory (SIMULATION)"


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.benchmark import BENCH_POSTURES, PLANE_SETS
    from pipeline.benchmark.config import PUSH_DIRECTIONS
    from pipeline.spec import MODES, PRIORS
    from pipeline.synthetic.hmr import HMRConfig

    hmr = HMRConfig()

    p = sub.add_parser(
        NAME,
        help=HELP,
        description=(
            "Simulate N subjects in each posture, register every capture in the paper's three configurations "
            "and score each scan plane against the simulation's ground truth. Writes report.md, report.json "
            "and box plots to --out and prints the tables."
        ),
    )
    p.add_argument(
        "suite",
        nargs="?",
        choices=("synthetic", "real", "tracking"),
        default="synthetic",
        help=(
            "synthetic: the simulated cohort (default); real: SegFit's EgoBody development scans (--data); "
            "tracking: the probe's marker rig in simulated first-person frames (--n frames per distance)"
        ),
    )
    p.add_argument("--data", default=None, help="real: SegFit's example/egobody folder (default $PIPG_REAL_DATA)")
    p.add_argument(
        "--variants",
        nargs="+",
        choices=("upright", "lying"),
        default=["upright", "lying"],
        help="real: capture variants (default both)",
    )
    p.add_argument("--limit", type=positive_int, default=None, help="real: score only the first N persons")
    p.add_argument("--n", type=positive_int, default=None, help="number of subjects (default 10; --quick: 2)")
    p.add_argument(
        "--seed",
        type=non_negative_int,
        default=0,
        help="the same seed gives the same cohort, captures and novices (default 0)",
    )
    p.add_argument(
        "--quick", action="store_true", help=f"{QUICK_SUBJECTS} subjects on the '{QUICK_PRESET}' simulator preset"
    )
    p.add_argument("--out", default=DEFAULT_OUT, help=f"report directory (default {DEFAULT_OUT}/)")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty --out")
    p.add_argument(
        "--postures",
        nargs="+",
        choices=BENCH_POSTURES,
        default=["supine", "left_lateral"],
        help="default: supine left_lateral",
    )
    p.add_argument(
        "--modes",
        nargs="+",
        choices=MODES,
        default=list(MODES),
        help="registration configurations (default: all three)",
    )
    p.add_argument(
        "--priors",
        choices=PRIORS,
        default="auto",
        help="auto: the simulated mesh-recovery priors (default); pointcloud: the prior-free start (use --modes full)",
    )
    p.add_argument(
        "--preset", default=None, help="simulator preset: default (paper-like) or small (fast); --quick: small"
    )
    p.add_argument(
        "--depth-noise",
        type=float,
        default=1.0,
        metavar="SCALE",
        help="factor on the ToF depth noise σ(z) (default 1; 0: noiseless)",
    )
    p.add_argument(
        "--prior-bias",
        default=None,
        metavar="MEAN_MM[,SD_MM]",
        help=(
            "depth bias of the simulated mesh-recovery priors along each optical axis, in millimetres "
            f"(default {1000 * hmr.depth_bias_mean:g},{1000 * hmr.depth_bias_sd:g})"
        ),
    )
    p.add_argument(
        "--planes",
        choices=PLANE_SETS,
        default="paper",
        help="paper: the paper's measured planes per posture (default); all: every offered plane",
    )
    p.add_argument(
        "--compliance-mm",
        type=float,
        default=10.0,
        help="novice's slip along the skin, SD per direction in mm (default 10)",
    )
    p.add_argument(
        "--compliance-tilt-deg", type=float, default=5.0, help="novice's tilt error SD in degrees (default 5)"
    )
    p.add_argument(
        "--compliance-spin-deg", type=float, default=5.0, help="novice's spin error SD in degrees (default 5)"
    )
    p.add_argument(
        "--push",
        choices=PUSH_DIRECTIONS,
        default="beam",
        help="e_depth: push the probe onto the skin along the predicted beam (default, as the paper) or skin normal",
    )
    p.add_argument(
        "--threads",
        type=non_negative_int,
        default=1,
        help="torch intra-op threads during the run (default 1: the same figures on any machine; 0: torch's default)",
    )
    p.add_argument(
        "--no-stratify",
        action="store_true",
        help="take the first subjects drawn instead of alternating sex and BMI band",
    )
    p.set_defaults(func=run)


def _prior_bias(text: str | None) -> tuple[float | None, float | None]:
    from pipeline.benchmark import BenchError

    if text is None:
        return None, None
    parts = text.split(",")
    try:
        values = [float(x) / 1000.0 for x in parts]
    except ValueError:
        raise BenchError(f"--prior-bias takes MEAN_MM or MEAN_MM,SD_MM (millimetres), got {text!r}") from None
    if len(values) > 2:
        raise BenchError(f"--prior-bias takes at most two numbers, got {text!r}")
    return values[0], (values[1] if len(values) == 2 else None)


def config_from_args(args: argparse.Namespace):
    """The :class:`pipeline.benchmark.BenchConfig` the options ask for."""
    import numpy as np

    from pipeline.benchmark import BenchConfig, NoviceConfig

    mean, sd = _prior_bias(args.prior_bias)
    return BenchConfig(
        n_subjects=args.n if args.n is not None else (QUICK_SUBJECTS if args.quick else 10),
        postures=tuple(args.postures),
        seed=args.seed,
        synth_preset=args.preset or (QUICK_PRESET if args.quick else "default"),
        depth_noise_scale=args.depth_noise,
        prior_bias_mean=mean,
        prior_bias_sd=sd,
        modes=tuple(args.modes),
        priors=args.priors,
        planes=args.planes,
        novice=NoviceConfig(
            position_sd=args.compliance_mm / 1000.0,
            tilt_sd=float(np.deg2rad(args.compliance_tilt_deg)),
            spin_sd=float(np.deg2rad(args.compliance_spin_deg)),
            push=args.push,
        ),
        stratify=not args.no_stratify,
        torch_threads=args.threads or None,
    )


def _command(args: argparse.Namespace, config) -> str:
    """The equivalent command line with every option spelled out."""
    import shlex

    parts = [
        "pipg",
        "bench",
        "--n",
        str(config.n_subjects),
        "--seed",
        str(config.seed),
        "--postures",
        *config.postures,
        "--modes",
        *config.modes,
        "--priors",
        config.priors,
        "--preset",
        config.synth_preset,
        "--depth-noise",
        f"{config.depth_noise_scale:g}",
        "--planes",
        config.planes,
        "--compliance-mm",
        f"{args.compliance_mm:g}",
        "--compliance-tilt-deg",
        f"{args.compliance_tilt_deg:g}",
        "--compliance-spin-deg",
        f"{args.compliance_spin_deg:g}",
        "--push",
        args.push,
        "--out",
        args.out,
    ]
    if args.prior_bias is not None:
        parts += ["--prior-bias", args.prior_bias]
    parts += ["--threads", str(config.torch_threads or 0)]
    if args.no_stratify:
        parts.append("--no-stratify")
    if args.quick:
        parts.append("--quick")
    return shlex.join(parts)


def _git() -> dict[str, object] | None:
    """The checkout's commit and whether it has local changes (read-only git queries), or None."""
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], check=False, cwd=root, capture_output=True, text=True, timeout=10
        )
        status = subprocess.run(
            ["git", "status", "--porcelain"], check=False, cwd=root, capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.SubprocessError):
        return None
    if head.returncode != 0:
        return None
    return {"commit": head.stdout.strip(), "local_changes": bool(status.stdout.strip())}


def _throttled(callback, interval_s: float = 0.25):
    """``callback`` called at most every ``interval_s`` unless the stage changes (the cohort reports often)."""
    import time

    last_stage: str | None = None
    last_t = 0.0

    def forward(stage: str, fraction: float) -> None:
        nonlocal last_stage, last_t
        now = time.monotonic()
        if stage != last_stage or now - last_t >= interval_s or fraction >= 1.0:
            last_stage, last_t = stage, now
            callback(stage, fraction)

    return forward


def run(args: argparse.Namespace) -> int:
    if args.suite == "real":
        return run_real(args)
    if args.suite == "tracking":
        return run_tracking(args)
    import time

    from backend.commands.progress_bar import ProgressBar
    from pipeline.benchmark import check_output_dir, run_cohort, summarize, tables_markdown, write_report

    config = config_from_args(args)
    out = check_output_dir(args.out, args.overwrite)  # refuse before spending minutes on the run
    n_cases = config.n_subjects * len(config.postures)
    print(
        f"SIMULATION benchmark: {config.n_subjects} subjects x {len(config.postures)} postures = {n_cases} cases, "
        f"modes {', '.join(config.modes)}, simulator preset {config.synth_preset}, seed {config.seed}"
    )
    t0 = time.perf_counter()
    with ProgressBar("bench") as bar:
        result = run_cohort(config, progress=_throttled(bar))
    summary = summarize(result)
    files = write_report(
        result, out, {"command": _command(args, config), "git": _git()}, overwrite=args.overwrite, summary=summary
    )
    print()
    print(tables_markdown(summary))
    print()
    failed = sum(1 for f in summary.failures)
    print(f"{n_cases} cases in {time.perf_counter() - t0:.0f} s; {failed} failed run(s) (listed in the report)")
    print(f"wrote {files.markdown}, {files.json} and {len(files.figures)} figures in {files.directory}/ (SIMULATION)")
    return 0


def run_tracking(args: argparse.Namespace) -> int:
    """The probe-tracking benchmark (see :mod:`pipeline.benchmark.tracking`), SIMULATION."""
    from pathlib import Path

    from backend.commands.progress_bar import ProgressBar
    from pipeline.benchmark import check_output_dir
    from pipeline.benchmark.tracking import TrackingBenchConfig, run_tracking_bench, write_tracking_report

    out = check_output_dir(args.out, args.overwrite)
    frames = args.n if args.n is not None else (10 if args.quick else 40)
    config = TrackingBenchConfig(frames_per_distance=frames, track_frames=30 if args.quick else 90, seed=args.seed)
    print(f"SIMULATION tracking benchmark: {frames} frames per distance, {len(config.distances)} distances")
    with ProgressBar("tracking") as bar:
        report = run_tracking_bench(config, progress=_throttled(bar))
    md = write_tracking_report(report, Path(out))
    print()
    print(md.read_text(encoding="utf-8"))
    print(f"wrote {md} and {Path(out) / 'report.json'} (SIMULATION)")
    return 0


def run_real(args: argparse.Namespace) -> int:
    """The real-data benchmark (see :mod:`pipeline.benchmark.real`)."""
    import os
    import time
    from pathlib import Path

    from tqdm import tqdm

    from pipeline.benchmark import check_output_dir
    from pipeline.benchmark.real import real_report_markdown, summarize_real, write_real_report
    from pipeline.benchmark.real import run_real as score_all
    from pipeline.benchmark.real_data import RealDataError, development_persons, development_scans, make_case

    data = args.data or os.environ.get("PIPG_REAL_DATA")
    if not data:
        raise RealDataError("pipg bench real needs --data DIR (SegFit's example/egobody folder) or $PIPG_REAL_DATA")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    out = check_output_dir(args.out if args.out != DEFAULT_OUT else str(Path(DEFAULT_OUT) / "real"), args.overwrite)
    persons = development_persons(development_scans(data))[: args.limit]
    cases = [make_case(p, v) for p in persons for v in args.variants]
    print(
        f"REAL DATA benchmark: {len(persons)} development persons x {len(args.variants)} variants = {len(cases)} cases"
    )
    t0 = time.perf_counter()
    with tqdm(total=len(cases), desc="bench real", unit="case") as bar:
        scores = score_all(cases, progress=lambda s: bar.update(1))
    path = write_real_report(scores, out)
    print()
    print(real_report_markdown(summarize_real(scores), [])[:2000])
    print(f"{len(cases)} cases in {time.perf_counter() - t0:.0f} s; wrote {path} and report.json (REAL DATA)")
    return 0
