"""The recorder's inbox: samples between the Zenoh callback and the writer thread, bounded in count *and* bytes.

A bound in samples alone lets memory grow with the payloads: 8192 depth frames of the largest D435 mode
(1280 x 720 x 2 bytes) are 15 GB if the writer stalls (a slow disk). Here a sample is refused, and counted, when
either bound would be passed; the writer's ``get`` gives the room back. A single sample larger than the byte bound
is refused whatever the queue holds. Pure and thread-safe: the callback puts without blocking, the writer waits.
"""

from __future__ import annotations

import threading
from collections import deque

Item = tuple[str, bytes, int]  # (key, payload, receive time [ns])


class ByteBoundedInbox:
    def __init__(self, max_items: int, max_bytes: int):
        if max_items < 1 or max_bytes < 1:
            raise ValueError(f"max_items and max_bytes must be >= 1, got {max_items}, {max_bytes}")
        self.max_items, self.max_bytes = max_items, max_bytes
        self._q: deque[Item] = deque()
        self._bytes = 0
        self._cv = threading.Condition()

    def put_nowait(self, item: Item) -> bool:
        """Queue ``item``; False (and nothing queued) when it would pass either bound."""
        n = len(item[1])
        with self._cv:
            if len(self._q) >= self.max_items or self._bytes + n > self.max_bytes:
                return False
            self._q.append(item)
            self._bytes += n
            self._cv.notify()
            return True

    def get(self, timeout_s: float | None = None) -> Item | None:
        """The oldest item, waiting up to ``timeout_s`` (None: forever) for one; None if none came."""
        with self._cv:
            if not self._q and not self._cv.wait_for(lambda: bool(self._q), timeout_s):
                return None
            item = self._q.popleft()
            self._bytes -= len(item[1])
            return item

    def get_nowait(self) -> Item | None:
        return self.get(0.0)

    @property
    def bytes(self) -> int:
        with self._cv:
            return self._bytes

    def __len__(self) -> int:
        with self._cv:
            return len(self._q)
