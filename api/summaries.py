"""The controller's cycle summaries as the API hears them: the last N kept, each fanned out to the SSE
listeners through bounded asyncio queues.

The zenoh subscriber callback runs on a zenoh thread; it decodes the payload there and hands the
summary to the event loop (call_soon_threadsafe), where the deque and the queues live. A listener
that does not keep up loses its oldest events (counted), never blocks the others or zenoh.
"""
from __future__ import annotations

import asyncio
import logging
from collections import deque

import zenoh

from api.errors import ApiError
from ffva_service import wire

log = logging.getLogger("api.summaries")

CLOSED = object()  # the end-of-stream marker a listener gets when the API stops


class SummaryHub:
    def __init__(self, *, size: int, queue_size: int, max_listeners: int) -> None:
        self.recent: deque[dict] = deque(maxlen=size)
        self.queue_size = queue_size
        self.max_listeners = max_listeners
        self._listeners: set[asyncio.Queue] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self.closed = False
        self.received = 0
        self.malformed = 0
        self.dropped = 0  # events a slow listener lost

    @property
    def listeners(self) -> int:
        return len(self._listeners)

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self.closed = False

    # ------------------------------------------------------------ zenoh thread
    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            summary = wire.decode_controller_message(sample.payload.to_bytes(), "cycle summary")
            if type(summary.get("cycle")) is not int:
                raise wire.WireError("cycle summary: cycle must be an integer")
        except wire.WireError as exc:
            self.malformed += 1
            if self.malformed == 1 or self.malformed % 1000 == 0:
                log.warning("dropped malformed cycle summary (%d so far): %s", self.malformed, exc)
            return
        loop = self._loop
        if loop is None or self.closed:
            return
        try:
            loop.call_soon_threadsafe(self.publish, summary)
        except RuntimeError:  # the loop is closed: the API is stopping
            pass

    # ------------------------------------------------------------ event loop
    def publish(self, summary: dict) -> None:
        self.received += 1
        self.recent.append(summary)
        for queue in self._listeners:
            self._offer(queue, summary)

    def _offer(self, queue: asyncio.Queue, item) -> None:
        if queue.full():
            queue.get_nowait()
            self.dropped += 1
        queue.put_nowait(item)

    def subscribe(self, after_cycle: int | None = None) -> asyncio.Queue:
        """A new listener's queue, first filled with the kept summaries after after_cycle (if given)."""
        if self.closed:
            raise ApiError("unavailable", "the API is stopping")
        if len(self._listeners) >= self.max_listeners:
            raise ApiError("unavailable", f"too many cycle streams open (at most {self.max_listeners})")
        queue: asyncio.Queue = asyncio.Queue(maxsize=self.queue_size)
        if after_cycle is not None:
            for summary in self.recent:
                if summary["cycle"] > after_cycle:
                    self._offer(queue, summary)
        self._listeners.add(queue)
        return queue

    def unsubscribe(self, queue: asyncio.Queue) -> None:
        self._listeners.discard(queue)

    def close(self) -> None:
        """End every stream (their generators see CLOSED and return)."""
        self.closed = True
        for queue in list(self._listeners):
            self._offer(queue, CLOSED)

    def close_threadsafe(self) -> None:
        """close() from any thread or a signal handler."""
        loop = self._loop
        if loop is None:
            self.closed = True
            return
        try:
            loop.call_soon_threadsafe(self.close)
        except RuntimeError:
            self.closed = True
