"""``python -m pipeline.tracking rig [--out DIR] [--dpi N]``: the default rig's faces as printable images,
and its geometry in the probe frame as a Markdown table (the table docs/tracking.md carries)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2

from pipeline.tracking.render import marker_texture
from pipeline.tracking.rig import DEFAULT_RIG, MarkerRig


def rig_table(rig: MarkerRig = DEFAULT_RIG) -> str:
    """The rig's faces in P (millimetres): id, centre, outward normal, the printed marker's up."""

    def v(x, scale: float = 1.0) -> str:
        return "(" + ", ".join(f"{scale * c:+.1f}" if scale != 1 else f"{c:+.3f}" for c in x) + ")"

    rows = [f"| {f.marker_id} | {v(f.centre, 1000)} | {v(f.normal)} | {v(f.up)} |" for f in rig.faces]
    return "\n".join(["| id | centre mm | outward normal | marker up |", "|---|---|---|---|", *rows])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.tracking")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("rig", help="print the rig's geometry; with --out, write each face as a PNG to print")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--dpi", type=int, default=600)
    args = ap.parse_args(argv)
    print(rig_table())
    if args.out is not None:
        if args.dpi < 72:
            ap.error("--dpi must be at least 72")
        try:
            args.out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            ap.error(f"--out {args.out}: cannot make that folder ({e.strerror})")
        px = int(round(DEFAULT_RIG.face_size / 0.0254 * args.dpi))
        for f in DEFAULT_RIG.faces:
            path = args.out / f"face-{f.marker_id}.png"
            cv2.imwrite(str(path), marker_texture(DEFAULT_RIG, f.marker_id, px))
        side = 1000 * DEFAULT_RIG.face_size
        print(f"wrote {len(DEFAULT_RIG.faces)} faces ({px} px = {side:g} mm at {args.dpi} dpi) to {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
