"""Run inside a network namespace whose only interface is ``lo`` (see test_loopback.py).

Prints one JSON line: what happened without and with the loopback option.
"""

import asyncio
import json
import sys
import tempfile
from pathlib import Path

import httpx

from backend.settings import Settings
from backend.webrtc.client import ExpertClient, HeadsetClient, SignallingError
from tests.backend.support import LiveServer, headset_tracks, wait_until


async def attempt(loopback: bool) -> dict:
    data = Path(tempfile.mkdtemp())
    srv = LiveServer(Settings(data_dir=data, webrtc_loopback=loopback)).start()
    out: dict = {"loopback": loopback}
    try:
        s = httpx.post(f"{srv.url}/api/sessions").json()
        headset = HeadsetClient(srv.url, s["id"], s["headset_token"], headset_tracks(), loopback=loopback)
        try:
            await headset.connect(timeout=15)
        except SignallingError as e:
            out["error"] = e.detail
            await headset.close()
            return out
        expert = ExpertClient(srv.url, s["id"], s["expert_token"], loopback=loopback)
        link = srv.ctx.hub.headset(s["id"])
        await wait_until(lambda: all(link.consumer(r).frames >= 3 for r in ("fpv", "ultrasound")), 15, what="frames")
        await expert.connect()
        await wait_until(lambda: all(c.frames >= 3 for c in expert.consumers.values()), 15, what="relayed frames")
        pairs = [p for p in link.pc.sctp.transport.transport.iceGatherer._connection.get_statistics() if p.selected]
        out.update(
            frames={r: link.consumer(r).frames for r in ("fpv", "ultrasound")},
            relayed={r: c.frames for r, c in expert.consumers.items()},
            candidates=sorted(
                {ln.split()[4] for ln in headset.answer["sdp"].splitlines() if ln.startswith("a=candidate")}
            ),
            selected=len(pairs),
        )
        await expert.close()
        await headset.close()
    finally:
        srv.stop()
    return out


async def main() -> None:
    print(json.dumps([await attempt(False), await attempt(True)]))


if __name__ == "__main__":
    asyncio.run(main())
    sys.exit(0)
