"""A viewer of the 3D console without a browser: a real websocket connection to its viser server.

viser gives each connection its own client handle once the connection has sent its first camera
(as viser's web client does when its canvas is up), and the console turns that into a
:class:`~console.viewer.Viewer` with its own scene and panel; the messages viser sends are read
(and counted) so that the connection stays live. Tests drive the viewer's panel on the server
side, as viser delivers a tab's clicks (``gui.plane.value = ...``).
"""

from __future__ import annotations

import asyncio
import threading
import time

import msgspec

from console.server import ConsoleServer
from console.viewer import Viewer

#: The camera a tab reports first, in viser's wire format (a msgpack map with its ``type``), as viser's
#: web client sends it: viser counts a connection as a client from then on.
FIRST_CAMERA = {
    "type": "ViewerCameraMessage",
    "wxyz": [1.0, 0.0, 0.0, 0.0],
    "position": [0.0, -1.0, 1.0],
    "fov": 1.0,
    "near": 0.01,
    "far": 100.0,
    "image_height": 720,
    "image_width": 1280,
    "look_at": [0.0, 0.0, 0.0],
    "up_direction": [0.0, 0.0, 1.0],
}


class ViserTab:
    """One connection to ``console``'s viser server, held open on its own thread.

    Args:
        console: A started console.
        timeout: Seconds to wait for the console's viewer of this connection.

    Attributes:
        viewer: The console's viewer of this connection.
        received: Messages viser has sent to it.
    """

    def __init__(self, console: ConsoleServer, timeout: float = 30.0):
        import viser

        self.received = 0
        self._url = f"ws://127.0.0.1:{console.port}"
        self._protocol = f"viser-v{viser.__version__}"
        self._closed = threading.Event()
        self._opened = threading.Event()
        self._error: BaseException | None = None
        before = set(console.viewers)
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), name="viser-tab", daemon=True)
        self._thread.start()
        if not self._opened.wait(timeout):
            raise TimeoutError(f"no websocket to {self._url}: {self._error}")
        deadline = time.monotonic() + timeout
        while not (new := set(console.viewers) - before):
            if time.monotonic() > deadline:
                raise TimeoutError("the console made no viewer of the new connection")
            time.sleep(0.02)
        self.viewer: Viewer = console.viewers[new.pop()]

    async def _run(self) -> None:
        from websockets.asyncio.client import connect
        from websockets.typing import Subprotocol

        try:
            async with connect(self._url, subprotocols=[Subprotocol(self._protocol)], max_size=None) as ws:
                await ws.send(msgspec.msgpack.encode(FIRST_CAMERA))
                self._opened.set()
                while not self._closed.is_set():
                    try:
                        await asyncio.wait_for(ws.recv(), 0.1)
                        self.received += 1
                    except TimeoutError:
                        continue
        except Exception as e:  # surfaced by __init__'s timeout
            self._error = e

    def close(self) -> None:
        self._closed.set()
        self._thread.join(10)

    def __enter__(self) -> ViserTab:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
