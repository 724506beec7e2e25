import subprocess
import sys

from pipeline.capture import load_capture


def pipg(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "backend.cli", *args], capture_output=True, text=True)


def test_synth_writes_a_valid_labelled_capture(tmp_path):
    out = tmp_path / "cap"
    r = pipg("synth", "--posture", "left_lateral", "--seed", "2", "--preset", "small", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "SIMULATION" in r.stdout
    cap = load_capture(out)
    assert cap.posture_hint == "left_lateral" and cap.is_simulation
    assert (out / "gt" / "mesh.ply").is_file() and (out / "gt" / "subject.json").is_file()


def test_synth_refuses_to_overwrite_and_bad_options(tmp_path):
    out = tmp_path / "cap"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    r = pipg("synth", "--preset", "small", "--out", str(out))
    assert r.returncode == 2 and "already exists" in r.stderr and "Traceback" not in r.stderr
    assert (out / "keep.txt").read_text() == "mine"
    r = pipg("synth", "--preset", "huge", "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "unknown simulator preset" in r.stderr


def test_synth_checks_the_destination_and_numbers_before_simulating(tmp_path):
    (tmp_path / "notes.txt").write_text("precious")
    r = pipg("synth", "--preset", "small", "--out", str(tmp_path / "notes.txt"), "--overwrite")
    assert r.returncode == 2 and "not a PIPG capture" in r.stderr and "Traceback" not in r.stderr
    assert (tmp_path / "notes.txt").read_text() == "precious"
    r = pipg("synth", "--preset", "small", "--out", str(tmp_path / "notes.txt" / "cap"))
    assert r.returncode == 2 and "not a directory" in r.stderr and "Traceback" not in r.stderr
    assert "simulating" not in r.stderr, "the destination is checked before any simulation runs"
    r = pipg("synth", "--preset", "small", "--seed", "-1", "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "expected an integer >= 0" in r.stderr


def test_an_unwritable_output_is_an_error_not_a_traceback(tmp_path):
    (tmp_path / "file").write_text("")
    r = pipg("body", "--out", str(tmp_path / "file" / "body.ply"))
    assert r.returncode == 2 and r.stderr.startswith("error:") and "Traceback" not in r.stderr
