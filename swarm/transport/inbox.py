"""A bounded FIFO of samples that a thread pulls from: the :class:`~swarm.transport.base.Inbox`
of the in-memory backend and of the fault layer (the Zenoh backend pulls from
Zenoh's own channel instead).

A full inbox makes the pushing side wait for room, as a Zenoh ``FifoChannel``
makes the session's receive thread wait; after ``block_s`` it drops the sample
and counts it (:attr:`QueueInbox.dropped`), so a consumer that never pulls cannot
hang the publisher for ever (the in-memory bus delivers on the publisher's thread).
"""

from __future__ import annotations

import logging
import threading
from collections import deque

from swarm.clock import WALL, Clock

__all__ = ["QueueInbox"]

log = logging.getLogger(__name__)


class QueueInbox:
    """Up to ``capacity`` ``(key, payload)`` samples, oldest first (thread-safe)."""

    #: thread hand-offs of a sample on its way to the puller (the fault layer's inbox: 2)
    hops = 1

    def __init__(self, capacity: int, *, clock: Clock = WALL, block_s: float = 5.0, on_close=None):
        if type(capacity) is not int or capacity < 1:
            raise ValueError(f"capacity = {capacity!r}: expected an int >= 1")
        self.capacity = capacity
        self.dropped = 0
        self._q: deque[tuple[str, bytes]] = deque()
        self._cond = threading.Condition()
        self._clock = clock
        self._block_s = block_s
        self._closed = False
        self._on_close = on_close

    @property
    def closed(self) -> bool:
        return self._closed

    def push(self, key: str, payload: bytes) -> bool:
        """Append a sample, waiting (at most ``block_s``) while the inbox is full;
        False (counted) if it was dropped, or if the inbox is closed."""
        clock = self._clock
        with self._cond:
            if len(self._q) >= self.capacity and not self._closed:
                deadline = clock.now() + self._block_s
                while len(self._q) >= self.capacity and not self._closed:
                    left = deadline - clock.now()
                    if left <= 0:
                        self.dropped += 1
                        log.error("inbox full (%d samples) for %.1f s: dropped a sample on %s",
                                  self.capacity, self._block_s, key)
                        return False
                    clock.wait(self._cond, left)
            if self._closed:
                return False
            self._q.append((key, payload))
            self._cond.notify_all()
            return True

    def try_recv(self) -> tuple[str, bytes] | None:
        """The oldest sample, or None if there is none now."""
        with self._cond:
            if not self._q:
                return None
            item = self._q.popleft()
            self._cond.notify_all()
            return item

    def recv(self, timeout_s: float | None = None, *, clock: Clock | None = None) -> tuple[str, bytes] | None:
        """The oldest sample, waiting for one at most ``timeout_s`` (None: until one comes
        or the inbox is closed) on ``clock`` (default: the inbox's); None on timeout or
        once closed and empty."""
        clock = clock or self._clock
        with self._cond:
            deadline = None if timeout_s is None else clock.now() + timeout_s
            while not self._q:
                if self._closed:
                    return None
                if deadline is None:
                    clock.wait(self._cond, None)
                    continue
                left = deadline - clock.now()
                if left <= 0:
                    return None
                clock.wait(self._cond, left)
            item = self._q.popleft()
            self._cond.notify_all()
            return item

    def close(self) -> None:
        """Stop delivery; wake every waiter (what is queued may still be pulled).  Idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        if self._on_close is not None:
            self._on_close()
