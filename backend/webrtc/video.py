"""Consuming a received video track: keep the latest frame, measure the frame rate.

The backend must read every track it receives (aiortc queues decoded frames of an
unread track without bound), and the latest frame of each is what later stages
(snapshots, the console) need. :class:`TrackConsumer` reads one track in a task
until it ends, keeping only the newest frame.
"""

from __future__ import annotations

import asyncio
import collections
import time
from dataclasses import dataclass
from typing import cast

import av
import numpy as np
from aiortc.mediastreams import MediaStreamError, MediaStreamTrack

#: The frame rate is measured over the arrivals of the last this many seconds.
FPS_WINDOW_S = 2.0


@dataclass(frozen=True)
class VideoStats:
    """A snapshot of one consumed track.

    Attributes:
        frames: Frames received since the track started.
        fps: Frames per second over the last :data:`FPS_WINDOW_S` (0 once the stream stalls).
        width, height: Size of the latest frame in pixels (None before the first).
        last_frame_age_s: Seconds since the latest frame (None before the first).
        live: The track has not ended.
    """

    frames: int
    fps: float
    width: int | None
    height: int | None
    last_frame_age_s: float | None
    live: bool


class TrackConsumer:
    """Reads ``track`` until it ends, keeping the newest frame and arrival times.

    Args:
        track: A video track (typically a ``MediaRelay`` proxy of the received track).
        role: ``fpv`` or ``ultrasound``, for logs and stats.
    """

    def __init__(self, track: MediaStreamTrack, role: str):
        self.track = track
        self.role = role
        self.frames = 0
        self.latest: av.VideoFrame | None = None
        self._arrivals: collections.deque[float] = collections.deque()
        self._last_arrival: float | None = None
        self._task: asyncio.Task | None = None
        self._new_frame = asyncio.Event()

    def start(self) -> None:
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._run(), name=f"pipg-video-{self.role}")

    @property
    def live(self) -> bool:
        return self._task is not None and not self._task.done()

    async def _run(self) -> None:
        while True:
            try:
                # A received video track yields decoded frames (packets only come from an encoded source).
                frame = cast(av.VideoFrame, await self.track.recv())
            except MediaStreamError:
                return
            now = time.monotonic()
            self.latest = frame
            self.frames += 1
            self._last_arrival = now
            self._arrivals.append(now)
            self._prune(now)
            self._new_frame.set()

    def _prune(self, now: float) -> None:
        while self._arrivals and self._arrivals[0] < now - FPS_WINDOW_S:
            self._arrivals.popleft()

    def fps(self) -> float:
        """Frames per second over the last window: (n-1) intervals over their span."""
        self._prune(time.monotonic())
        if len(self._arrivals) < 2:
            return 0.0
        span = self._arrivals[-1] - self._arrivals[0]
        return (len(self._arrivals) - 1) / span if span > 0 else 0.0

    def stats(self) -> VideoStats:
        f = self.latest
        age = None if self._last_arrival is None else time.monotonic() - self._last_arrival
        return VideoStats(
            frames=self.frames,
            fps=round(self.fps(), 2),
            width=None if f is None else int(f.width),
            height=None if f is None else int(f.height),
            last_frame_age_s=None if age is None else round(age, 3),
            live=self.live,
        )

    def latest_image(self) -> np.ndarray | None:
        """The newest frame as an (H,W,3) uint8 RGB array, or None before the first."""
        f = self.latest
        return None if f is None else f.to_ndarray(format="rgb24")

    async def next_frame(self, timeout: float | None = None) -> av.VideoFrame | None:
        """Wait for the next frame to arrive and return it."""
        self._new_frame.clear()
        await asyncio.wait_for(self._new_frame.wait(), timeout)
        return self.latest

    async def stop(self) -> None:
        """Stop reading (and stop the track); returns once the task has finished."""
        self.track.stop()
        if self._task is not None and not self._task.done():
            self._task.cancel()
            await asyncio.wait({self._task})
