"""Test support for the backend: a real uvicorn server on a free loopback port, small valid captures,
synthetic video tracks. Fixtures using them are in conftest.py."""

from __future__ import annotations

import asyncio
import json
import shutil
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import av
import numpy as np
import uvicorn
from aiortc.mediastreams import VideoStreamTrack

from backend.app import create_app
from backend.settings import Settings
from pipeline.capture import CameraView, Capture, PointCloud, save_capture
from pipeline.geometry import look_at


class LiveServer:
    """The service under uvicorn in a background thread (its own event loop), on 127.0.0.1.

    ``stop()`` then ``start()`` again on the same data directory is a server restart.
    """

    def __init__(self, settings: Settings, **app_kwargs):
        self.settings = settings
        self.app_kwargs = app_kwargs
        self.server: uvicorn.Server | None = None
        self.thread: threading.Thread | None = None
        self.url = ""

    def start(self) -> LiveServer:
        self.app = create_app(self.settings, **self.app_kwargs)
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{sock.getsockname()[1]}"
        # uvicorn installs no signal handlers outside the main thread.
        self.server = uvicorn.Server(uvicorn.Config(self.app, log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [sock]}, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the server did not start")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        if self.server is not None and self.thread is not None:
            self.server.should_exit = True
            self.thread.join(timeout=30)
            assert not self.thread.is_alive(), "the server did not stop"
        self.server = None

    @property
    def ctx(self):
        """The running app's parts (backend.context.AppContext)."""
        return self.app.state.pipg

    def call(self, fn, *args, timeout: float = 10.0):
        """Run ``fn(*args)`` (a coroutine function or plain function) on the server's event loop."""

        async def wrapper():
            out = fn(*args)
            return await out if asyncio.iscoroutine(out) else out

        return asyncio.run_coroutine_threadsafe(wrapper(), self.ctx.loop).result(timeout)

    async def acall(self, fn, *args, timeout: float = 10.0):
        """:meth:`call` without blocking the caller's event loop (where client peers run)."""

        async def wrapper():
            out = fn(*args)
            return await out if asyncio.iscoroutine(out) else out

        fut = asyncio.run_coroutine_threadsafe(wrapper(), self.ctx.loop)
        return await asyncio.wait_for(asyncio.wrap_future(fut), timeout)

    def server_tasks(self) -> int:
        """Number of asyncio tasks alive on the server's loop."""
        return self.call(lambda: len(asyncio.all_tasks()))


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def make_capture(rng: np.random.Generator, n_views: int = 2, n_points: int = 300) -> Capture:
    """A small valid capture: random images, cameras looking at the origin, a unit-scale cloud."""
    K = np.array([[100.0, 0, 16], [0, 100.0, 12], [0, 0, 1]])
    views = tuple(
        CameraView(
            id=f"{i:03d}",
            image=rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
            K=K,
            T_world_camera=look_at(np.array([np.cos(i), np.sin(i), 1.6]), np.zeros(3)),
            timestamp=0.5 * i,
        )
        for i in range(n_views)
    )
    pts = (0.3 * rng.normal(size=(n_points, 3))).astype(np.float32)
    return Capture(
        views=views, pointcloud=PointCloud(pts), posture_hint="supine", metadata={"simulation": {"test": True}}
    )


def capture_zip(tmp_path: Path, rng: np.random.Generator, name: str = "capture.zip", **kw) -> bytes:
    path = save_capture(make_capture(rng, **kw), tmp_path / name)
    return path.read_bytes()


class FlatVideoTrack(VideoStreamTrack):
    """A synthetic camera: uniform frames of one grey ``level`` and size, at aiortc's 30 fps pacing.

    Distinct levels and sizes per role let a viewer check which source a relayed frame came from.
    """

    def __init__(self, width: int, height: int, level: int):
        super().__init__()
        self.width, self.height, self.level = width, height, level
        self.sent = 0

    async def recv(self):
        pts, time_base = await self.next_timestamp()
        frame = av.VideoFrame.from_ndarray(np.full((self.height, self.width, 3), self.level, np.uint8), format="rgb24")
        frame.pts, frame.time_base = pts, time_base
        self.sent += 1
        return frame


FPV = dict(width=160, height=120, level=60)
ULTRASOUND = dict(width=128, height=96, level=200)


def headset_tracks() -> list[FlatVideoTrack]:
    return [FlatVideoTrack(**FPV), FlatVideoTrack(**ULTRASOUND)]


async def wait_until(predicate, timeout: float = 10.0, interval: float = 0.05, what: str = "condition"):
    """Poll ``predicate()`` (sync) until truthy; returns its value."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(interval)


def simulated_zip(case, tmp_path: Path, name: str = "sim.zip") -> bytes:
    """A simulated case's capture as the .zip a headset uploads (no ground truth)."""
    return save_capture(case.capture, tmp_path / name).read_bytes()


async def finished_job(url: str, job_id: str, token: str, timeout: float = 300.0) -> dict:
    """Poll ``GET /api/jobs/{job_id}`` until the job is done, failed or cancelled; returns it."""
    import httpx

    deadline = time.monotonic() + timeout
    async with httpx.AsyncClient() as c:
        while True:
            job = (await c.get(f"{url}/api/jobs/{job_id}", headers=bearer(token))).json()
            if job["state"] in ("done", "failed", "cancelled"):
                return job
            if time.monotonic() > deadline:
                raise AssertionError(f"job {job_id} did not finish in {timeout} s: {job}")
            await asyncio.sleep(0.2)


# --------------------------------------------------------------------------- stored registration results

#: A failed quality check in the pipeline's result.json format (issue 12): a fit that knows it failed.
LOW_CONFIDENCE_QUALITY: dict[str, Any] = {
    "ok": False,
    "reasons": [
        "free-space violations: 12% of points lie behind the fitted surface (limit 3%)",
        "left and right look swapped: the fitted left arm explains the right arm's points",
    ],
    "visible_distance_mm": 21.5,
    "scan_distance_mm": 18.0,
    "free_space_violation": 0.12,
    "explained_fraction": 0.71,
    "part_coverage": 0.81,
    "left_right_consistent": False,
    "support": "bed",
    "support_plausible": True,
    "posture": "supine",
    "posture_margin_mm": 42.0,
    "patient_points": 9000,
    "thresholds": {"max_free_space_violation": 0.03, "max_visible_distance_mm": 25.0, "min_explained_fraction": 0.6},
}

#: Proposed probe positions (W, metres) of :func:`write_result`'s targets.
RESULT_TARGETS = {"plax": [0.10, 0.20, 0.90], "psax": [0.12, 0.20, 0.90], "a4c": [0.16, 0.18, 0.88]}


def write_result(out_dir: Path, quality: dict[str, Any] | None = None) -> Path:
    """A registration result directory with result.json and targets.json in the conventions' format.

    ``quality`` is written as result.json's ``quality``; None writes a result as the pipeline did
    before the quality check existed (no such key).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    doc: dict[str, Any] = {
        "format": "pipg-registration",
        "version": 1,
        "body_model": "none",
        "posture": "supine",
        "planes": list(RESULT_TARGETS),
        "warnings": [],
    }
    if quality is not None:
        doc["quality"] = quality
    (out_dir / "result.json").write_text(json.dumps(doc, indent=1))
    targets = []
    for plane, x in RESULT_TARGETS.items():
        T = look_at(np.array(x) + [0, 0, 0.1], np.array(x))  # the beam straight down into the patient ...
        T[:3, 3] = x  # ... from the probe face at x
        targets.append(
            {
                "plane": plane,
                "T_world_probe": T.tolist(),
                "position": x,
                "landmark": "test",
                "rule": "test",
                "on_surface": True,
            }
        )
    (out_dir / "targets.json").write_text(json.dumps({"targets": targets}))
    return out_dir


@dataclass
class _CopiedResult:
    source: Path

    def save(self, out_dir) -> None:
        for f in self.source.iterdir():
            shutil.copy2(f, Path(out_dir) / f.name)


class StoredResult:
    """A registration function that "registers" any capture by copying a result directory.

    Why: the service's side of a result (quality, targets, approvals) is tested without running
    the pipeline; the directory is the pipeline's output format (write one with :func:`write_result`
    or take a real one and edit its result.json). Set :attr:`source` before each registration.
    """

    def __init__(self, source: Path):
        self.source = source

    def __call__(self, capture, config=None, progress=None) -> _CopiedResult:
        if progress is not None:
            progress("copying", 0.5)
        return _CopiedResult(self.source)


def poll_until(predicate, timeout: float = 20.0, what: str = "condition"):
    """Poll ``predicate`` every 0.1 s until it returns a true value (returned), or fail after ``timeout`` s
    (blocking)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def registered_session(
    url: str, tmp_path: Path, rng: np.random.Generator, headers: dict[str, str] | None = None
) -> dict:
    """A new session with a capture and a finished registration (the server's registration function must be
    a :class:`StoredResult` of a passing result, e.g. ``write_result(dir)``); returns the creation answer."""
    import httpx

    s = httpx.post(f"{url}/api/sessions", headers=headers).json()
    zip_bytes = capture_zip(tmp_path, rng, name=f"capture-{s['id'][:8]}.zip")
    r = httpx.post(
        f"{url}/api/sessions/{s['id']}/captures",
        content=zip_bytes,
        headers={**bearer(s["headset_token"]), "content-type": "application/zip"},
    )
    assert r.status_code == 201, r.text
    r = httpx.post(f"{url}/api/sessions/{s['id']}/registrations", headers=bearer(s["expert_token"]))
    assert r.status_code == 202, r.text
    job_url = f"{url}/api/jobs/{r.json()['job_id']}"

    def finished() -> dict | None:
        job = httpx.get(job_url, headers=bearer(s["expert_token"])).json()
        return None if job["state"] in ("queued", "running") else job

    job = poll_until(finished, 20, "the registration")
    assert job["state"] == "done", job
    return s


class FreezableHeadset:
    """A headset client (``HeadsetClient``) on its own event loop thread, which can be frozen: a headset that dies.

    Freezing stops its loop, so nothing more is sent (no ack, no SCTP or DTLS goodbye) and nothing
    received is answered, exactly as when the device hangs or leaves the network. ``close()``
    resumes the loop only to free the client's resources.
    """

    def __init__(self, url: str, session: dict):
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="freezable-headset", daemon=True)
        self._thread.start()
        self.client = self._run(self._make(url, session))

    @staticmethod
    async def _make(url: str, session: dict):
        from backend.webrtc.client import HeadsetClient

        return HeadsetClient(url, session["id"], session["headset_token"], headset_tracks(), loopback=True)

    def _run(self, coro, timeout: float = 20.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def connect(self) -> None:
        """Blocking (call it through ``asyncio.to_thread`` from a coroutine)."""
        self._run(self.client.connect())

    def freeze(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(5)
        assert not self._thread.is_alive(), "the headset's loop did not stop"

    def close(self) -> None:
        """Blocking: close the client (thawing a frozen loop for that) and its loop."""
        if self._thread.is_alive():
            self._run(self.client.close())
            self.freeze()
        else:
            self.loop.run_until_complete(self.client.close())
        self.loop.close()
