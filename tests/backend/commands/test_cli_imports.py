"""``pipg``'s start-up: its help and its refusals answer at once, without importing torch or the pipeline.

The cases run in one fresh interpreter (the test process has torch loaded already), in turn, so
the first one that pulls in a heavy module is the one named.
"""

import json
import subprocess
import sys

import pytest

#: What a command that does not run a registration must not pull in (seconds of imports each).
HEAVY = ("torch", "pipeline.registration", "pipeline.benchmark", "trimesh", "viser", "uvicorn")

#: (argv, exit status, a phrase of its output): help, usage errors and exposure refusals.
CASES = [
    (["--help"], 0, "headset-sim"),
    (["-v"], 2, "required: COMMAND"),
    (["nope"], 2, "invalid choice: 'nope'"),
    (["serve", "--port", "70000"], 2, "a TCP port"),
    (["serve", "--host", "0.0.0.0"], 2, "refusing to serve 0.0.0.0 without an operator token"),
    (["demo", "--host", "0.0.0.0"], 2, "refusing"),
]

_PROBE = """
import contextlib, io, json, sys
from backend.cli import main

heavy, cases = json.loads(sys.argv[1])
for argv, _, _ in cases:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code
    print(json.dumps([argv, rc, out.getvalue(), [m for m in heavy if m in sys.modules]]))
"""


def test_help_and_refusals_import_nothing_heavy():
    r = subprocess.run([sys.executable, "-c", _PROBE, json.dumps([HEAVY, CASES])], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    results = [json.loads(line) for line in r.stdout.splitlines()]
    assert len(results) == len(CASES), r.stdout + r.stderr
    for (argv, rc, says), (_, got, output, loaded) in zip(CASES, results):
        assert got == rc and says in output, (argv, output)
        assert loaded == [], f"pipg {' '.join(argv)} imported {loaded}"


def test_the_command_that_runs_gets_its_options():
    """Only the chosen command is set up in full: its options parse, the other commands are bare."""
    from backend.cli import build_parser

    args = build_parser("serve").parse_args(["serve", "--port", "0", "--max-jobs", "3"])
    assert (args.port, args.max_jobs) == (0, 3) and callable(args.func)
    with pytest.raises(SystemExit):
        build_parser("serve").parse_args(["check", "capture.zip"])  # check got no options
    assert build_parser().parse_args(["check", "capture.zip"]).capture == "capture.zip"
