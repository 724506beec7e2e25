"""``pipg demo``: the whole system on one machine — service, expert console and a simulated headset.

One command starts the PIPG service (uvicorn in a thread), creates a session, starts the
session's 3D console (a viser server on a loopback port, which the service proxies behind
the expert's credential: :mod:`backend.scenes`), and plays a simulated headset
in-process (:func:`backend.headset_sim.run_headset`: a synthetic patient, first-person
and ultrasound video over WebRTC, the capture upload and the registration request). Once
the registration is done it prints the expert page's URL; approving a target there makes
the simulated headset print it. Ctrl-C stops everything. Everything is a SIMULATION.

:class:`Demo` is the same thing as an object (tests, scripted runs).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ipaddress
import logging
import shutil
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import urlencode

from backend.commands.arg_types import non_negative_int, port, positive_int
from backend.exposure import check_exposure
from pipeline.errors import PipgError

if TYPE_CHECKING:  # imported when the demo starts: the service and the console take seconds to import
    import uvicorn
    from fastapi import FastAPI

    from console.server import ConsoleServer

log = logging.getLogger(__name__)

DESCRIPTION = """\
Runs the PIPG service, the expert's 3D console and a simulated headset with a
synthetic patient on this machine, registers the patient and prints the URL of
the expert page. Open it, approve a target, and the simulated headset prints it.
Everything is a SIMULATION.
"""

#: The person the demo's expert token is issued to (the audit log's ``actor_name``).
DEMO_EXPERT = "demo expert"


#: The command's name and its line in ``pipg --help``, which lists it without running :func:`register`.
NAME = "demo"
HELP = "service + expert console + simulated headset: open the printed URL"


def register(sub: argparse._SubParsersAction) -> None:
    from pipeline.capture import POSTURES

    p = sub.add_parser(NAME, help=HELP, description=DESCRIPTION)
    p.add_argument("--host", default="127.0.0.1", help="address the service listens on (default 127.0.0.1)")
    p.add_argument("--port", type=port, default=8000, help="the service's port (default 8000; 0: any free port)")
    p.add_argument(
        "--viser-port",
        type=port,
        default=8081,
        help="the 3D console's port on 127.0.0.1, reached through the service (default 8081; busy: the next free one)",
    )
    p.add_argument("--posture", choices=POSTURES, default="supine", help="the synthetic patient's posture")
    p.add_argument("--seed", type=non_negative_int, default=0, help="the same seed gives the same patient")
    p.add_argument(
        "--preset",
        choices=("small", "default"),
        default="small",
        help="simulator preset (default small: quicker capture and registration)",
    )
    p.add_argument(
        "--data-dir", default=None, help="where the service stores the session (default: a temporary directory)"
    )
    p.add_argument(
        "--loopback",
        action="store_true",
        default=None,
        help="WebRTC over 127.0.0.1 (automatic where loopback is the only interface)",
    )
    p.add_argument(
        "--exit-after-approvals",
        type=positive_int,
        default=None,
        metavar="N",
        help="stop once the headset has received N approved targets (scripted runs)",
    )
    p.add_argument(
        "--insecure-open-sessions",
        action="store_true",
        help="listen on a non-loopback --host: the demo's service has no operator token, so anyone who "
        "reaches it may create sessions",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds (exit status 1 if --exit-after-approvals was not reached)",
    )
    p.set_defaults(func=run)


@dataclass(frozen=True)
class DemoConfig:
    """What ``pipg demo`` runs (the command's options)."""

    host: str = "127.0.0.1"
    port: int = 8000
    viser_port: int = 8081
    posture: str = "supine"
    seed: int = 0
    preset: str = "small"
    data_dir: Path | None = None
    loopback: bool | None = None
    headset_fps: float = 10.0


def only_loopback() -> bool:
    """Whether this machine (network namespace) has no interface but loopback: aiortc then
    gathers no ICE candidate unless told to offer 127.0.0.1 (docs/protocol.md, 6.3)."""
    import aioice.ice

    return not aioice.ice.get_host_addresses(use_ipv4=True, use_ipv6=False)


def _display_host(host: str) -> str:
    """The host to put in a URL: a wildcard address becomes 127.0.0.1."""
    try:
        return "127.0.0.1" if ipaddress.ip_address(host).is_unspecified else host
    except ValueError:
        return host


def _bind(host: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        raise PipgError(f"cannot listen on {host}:{port} ({e.strerror}); pass another --port") from None
    return sock


class Demo:
    """The demo's three parts in this process, started by :meth:`start`, stopped by :meth:`stop`.

    Args:
        config: Ports, patient, data directory, WebRTC loopback.
        out: Where progress lines go (the headset's lines are prefixed ``headset |``).

    Attributes:
        url: The expert page's URL (with the session and its expert token).
        session_id, headset_token: The session.
        expert_token: The token the console and the page decide with: issued to the person
            :data:`DEMO_EXPERT`, so that the audit log names who approved (not only "expert").
        session_expert_token: The session's own expert token, which issued it.
        console: The :class:`console.server.ConsoleServer`.
        headset_lines: Every line the simulated headset printed.
    """

    def __init__(self, config: DemoConfig = DemoConfig(), out: Callable[[str], None] = print):
        self.config = config
        self.out = out
        self.t0 = time.perf_counter()
        self.loopback = config.loopback if config.loopback is not None else only_loopback()
        self._tmp: Path | None = None
        self.data_dir = config.data_dir
        self.server: uvicorn.Server | None = None
        self.app: FastAPI | None = None
        self.base_url = ""
        self.session_id = self.expert_token = self.headset_token = self.session_expert_token = ""
        self.console: ConsoleServer | None = None
        self.headset_lines: list[str] = []
        self.headset_error: BaseException | None = None
        self._server_thread: threading.Thread | None = None
        self._headset_thread: threading.Thread | None = None
        self._headset_loop: asyncio.AbstractEventLoop | None = None
        self._headset_task: asyncio.Task | None = None

    def say(self, line: str) -> None:
        self.out(f"[{time.perf_counter() - self.t0:5.1f} s] {line}")

    # ------------------------------------------------------------------ start

    def start(self) -> Demo:
        """Start the service, the session, the console and the headset (returns at once after)."""
        try:
            self._start_service()
            self._create_session()
            # The headset first: its simulation and upload then overlap the console's start-up.
            self._start_headset()
            self._start_console()
        except BaseException:
            self.stop()
            raise
        return self

    def _start_service(self) -> None:
        import uvicorn

        from backend.app import create_app
        from backend.settings import Settings

        if self.data_dir is None:
            self._tmp = Path(tempfile.mkdtemp(prefix="pipg-demo-"))
            self.data_dir = self._tmp
        settings = Settings(data_dir=Path(self.data_dir), webrtc_loopback=self.loopback)
        sock = _bind(self.config.host, self.config.port)
        host = _display_host(self.config.host)
        self.base_url = f"http://{host}:{sock.getsockname()[1]}"
        self.app = create_app(settings)
        # uvicorn installs no signal handlers outside the main thread: Ctrl-C stays ours.
        # No per-message deflate: the scene's websocket relays viser's messages (megabytes of points and meshes,
        # which compress poorly), and viser itself turns compression off for that reason.
        self.server = uvicorn.Server(
            uvicorn.Config(
                self.app, log_level="warning", lifespan="on", timeout_graceful_shutdown=3, ws_per_message_deflate=False
            )
        )
        self._server_thread = threading.Thread(
            target=self.server.run, kwargs={"sockets": [sock]}, name="pipg-service", daemon=True
        )
        self._server_thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if not self._server_thread.is_alive() or time.monotonic() > deadline:
                raise PipgError("the PIPG service did not start (see the log above)")
            time.sleep(0.02)
        loop = " (WebRTC over 127.0.0.1)" if self.loopback else ""
        self.say(f"service on {self.base_url}{loop}; data in {self.data_dir}")

    def _create_session(self) -> None:
        import httpx

        r = httpx.post(f"{self.base_url}/api/sessions", json={"label": "pipg demo (simulation)"}, timeout=10)
        if r.status_code != 201:
            raise PipgError(f"the service refused to create a session: HTTP {r.status_code}: {r.text}")
        s = r.json()
        self.session_id, self.headset_token, self.session_expert_token = s["id"], s["headset_token"], s["expert_token"]
        from console.client import BackendClient

        with BackendClient(self.base_url, self.session_id, self.session_expert_token, client_name="pipg-demo") as c:
            self.expert_token = c.issue_token(DEMO_EXPERT)["token"]
        self.say(f"session {self.session_id} created; expert token issued to {DEMO_EXPERT!r}")

    def _start_console(self) -> None:
        from console.client import BackendClient
        from console.server import ConsoleServer

        client = BackendClient(self.base_url, self.session_id, self.expert_token)
        # Loopback only, whatever --host says: the page reaches the scene through the service.
        if self.app is None:
            raise PipgError("the PIPG service is not running")
        self.console = ConsoleServer(client, host="127.0.0.1", port=self.config.viser_port).start()
        self.app.state.scenes.register(self.session_id, self.console.port, self.console.host)
        self.say(
            f"3D console (viser) on {self.console.url()} (loopback only: the page reaches it through the service, "
            "with the expert's credential)"
        )

    def _start_headset(self) -> None:
        from backend.headset_sim import HeadsetSimConfig, run_headset

        hs = HeadsetSimConfig(
            server=self.base_url,
            session_id=self.session_id,
            token=self.headset_token,
            posture=self.config.posture,
            seed=self.config.seed,
            preset=self.config.preset,
            loopback=self.loopback,
            fps=self.config.headset_fps,
        )
        ready = threading.Event()

        def line(text: str) -> None:
            self.headset_lines.append(text)
            self.out(f"headset | {text}")

        def main() -> None:
            loop = asyncio.new_event_loop()
            self._headset_loop = loop
            try:
                self._headset_task = loop.create_task(run_headset(hs, out=line))
                ready.set()
                loop.run_until_complete(self._headset_task)
            except asyncio.CancelledError:
                pass
            except Exception as e:  # reported by wait_for_registration and the run loop
                self.headset_error = e
                self.out(f"headset | error: {e}")
            finally:
                ready.set()
                loop.run_until_complete(loop.shutdown_asyncgens())
                loop.close()

        self._headset_thread = threading.Thread(target=main, name="pipg-headset-sim", daemon=True)
        self._headset_thread.start()
        ready.wait(10)

    # ------------------------------------------------------------------ running

    @property
    def url(self) -> str:
        """The expert page: the service's ``/`` with the session and the expert token (the page finds the scene)."""
        return f"{self.base_url}/?{urlencode({'session': self.session_id, 'token': self.expert_token})}"

    def wait_for_registration(self, timeout: float = 600.0) -> str:
        """Block until the console shows a registration; returns its id.

        Raises:
            PipgError: the registration failed, the headset stopped, or ``timeout`` passed.
        """
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            c = self.console
            if c is not None and c.registration_id is not None and c.targets:
                return c.registration_id
            job = c.status.latest_job if c is not None and c.status is not None else None
            if job is not None and job.state in ("failed", "cancelled"):
                raise PipgError(f"the registration {job.state}: {job.error or 'see the log'}")
            if self.headset_error is not None:
                raise PipgError(f"the simulated headset stopped: {self.headset_error}")
            time.sleep(0.2)
        raise PipgError(f"no registration after {timeout:.0f} s")

    def approvals_received(self) -> int:
        """Approvals the headset acknowledged (from the session's audit log)."""
        if self.console is None:
            raise PipgError("the demo is not running")
        return sum(1 for e in self.console.client.audit() if e.action == "approval_acked")

    # ------------------------------------------------------------------ stop

    def stop(self) -> None:
        """Stop the headset, the console and the service (in that order); idempotent."""
        loop, task = self._headset_loop, self._headset_task
        if loop is not None and task is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(task.cancel)
        if self._headset_thread is not None:
            self._headset_thread.join(timeout=15)
            self._headset_thread = None
        if self.console is not None:
            if self.app is not None:
                self.app.state.scenes.unregister(self.session_id)
            self.console.stop()
            self.console = None
        if self.server is not None and self._server_thread is not None:
            self.server.should_exit = True
            self._server_thread.join(timeout=15)
            self.server = None
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def __enter__(self) -> Demo:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _stop_on_sigterm() -> None:
    """SIGTERM (``kill``, a service manager) and SIGINT stop the demo as Ctrl-C does: cleanly.

    Why SIGINT too: a shell without job control starts background commands with SIGINT
    ignored, and Python then installs no handler of its own.
    """
    import signal

    def stop(signum, frame):
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)


def run(args: argparse.Namespace) -> int:
    if args.exit_after_approvals is not None and args.exit_after_approvals < 1:
        raise PipgError("--exit-after-approvals must be at least 1")
    check_exposure(args.host, None, args.insecure_open_sessions)  # the demo's service has no operator token
    config = DemoConfig(
        host=args.host,
        port=args.port,
        viser_port=args.viser_port,
        posture=args.posture,
        seed=args.seed,
        preset=args.preset,
        data_dir=Path(args.data_dir) if args.data_dir else None,
        loopback=args.loopback,
    )

    def out(line: str) -> None:
        print(line, flush=True)

    _stop_on_sigterm()
    out("PIPG demo — SIMULATION: synthetic patient, simulated headset")
    demo = Demo(config, out)
    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    try:
        demo.start()
        wait = 600.0 if deadline is None else max(1.0, deadline - time.monotonic())
        rid = demo.wait_for_registration(wait)
        console = demo.console
        n = len(console.targets) if console is not None else 0
        demo.say(f"registration {rid[:8]} ready: {n} probe targets proposed")
        out("")
        out("Open the expert console:")
        out(f"  {demo.url}")
        out("Approve a target there: the simulated headset prints it here. Ctrl-C stops the demo.")
        out("(The URL holds the session's expert token: fine for a local demo; see docs/console.md.)")
        out("")
        while deadline is None or time.monotonic() < deadline:
            if args.exit_after_approvals is not None and demo.approvals_received() >= args.exit_after_approvals:
                demo.say(f"the headset received {args.exit_after_approvals} approved target(s); stopping")
                return 0
            if demo.headset_error is not None:
                raise PipgError(f"the simulated headset stopped: {demo.headset_error}")
            time.sleep(0.5)
        if args.exit_after_approvals is not None:
            print(
                f"error: timed out after {args.timeout:g} s before {args.exit_after_approvals} approval(s)",
                file=sys.stderr,
            )
            return 1
        demo.say("time is up; stopping")
        return 0
    except KeyboardInterrupt:
        out("")
        demo.say("stopping")
        return 0
    finally:
        demo.stop()
        out("demo stopped")


if __name__ == "__main__":  # ``python -m backend.commands.demo`` until ``demo`` is in backend.cli.COMMANDS
    _p = argparse.ArgumentParser(prog="pipg demo", description=DESCRIPTION)
    _sub = _p.add_subparsers(dest="command")
    register(_sub)
    _args = _p.parse_args(["demo", *sys.argv[1:]])
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        sys.exit(run(_args))
    except PipgError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
