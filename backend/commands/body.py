"""``pipg body``: load a body model and describe it."""

from __future__ import annotations

import argparse

#: The command's name and its line in ``pipg --help``, which lists it without running :func:`register`.
NAME = "body"
HELP = "load a body model and describe it"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(NAME, help=HELP)
    p.add_argument("--model", default="anny", help="anny (default) or smplx ($PIPG_SMPLX_DIR)")
    p.add_argument("--out", help="write the rest-pose mesh to this file (.ply, .obj)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from pipeline.body import PART_NAMES, load_body_model

    body = load_body_model(args.model)
    posed = body.posed(body.default_params())
    height = float(np.ptp(posed.vertices[:, 2]))
    counts = np.bincount(body.part_labels, minlength=len(PART_NAMES))
    print(f"{body.name}: {body.num_vertices} vertices, {len(body.faces)} faces, rest height {height:.2f} m")
    print("shape coefficients: " + ", ".join(body.shape_names))
    print("parts: " + ", ".join(f"{n} {c}" for n, c in zip(PART_NAMES, counts)))
    if args.out:
        posed.trimesh().export(args.out)
        print(f"wrote the rest mesh to {args.out}")
    return 0
