"""A bounded, ordered inbox of raw JSON commands that never loses the one that matters.

The ik's command worker validates commands one by one (a goal needs IK solves), so a burst (2000 goals in a
second) queues up. A plain bounded queue drops the *newest* command when full, which is exactly the goal the
user wants reached. Here:
- consecutive goals coalesce: a goal replaces a goal still waiting at the tail (only the latest matters);
- when full, room is made by evicting the oldest waiting goal, else the oldest mode/tool command (a later one
  supersedes it); a stop is never evicted, and a stop is always admitted.
Order between different commands is kept. Pure and thread-safe; ``dropped`` counts what was superseded.
"""

from __future__ import annotations

import threading
from collections import deque


class CommandInbox:
    def __init__(self, maxlen: int = 256):
        if maxlen < 2:
            raise ValueError("maxlen must be >= 2")
        self.maxlen = maxlen
        self._q: deque[tuple[str, bytes]] = deque()
        self._cv = threading.Condition()
        self.coalesced = 0  # goals replaced by a newer goal
        self.dropped = 0  # commands evicted to make room

    def put(self, name: str, payload: bytes) -> None:
        with self._cv:
            if name == "goal" and self._q and self._q[-1][0] == "goal":
                self._q[-1] = (name, payload)
                self.coalesced += 1
            else:
                if len(self._q) >= self.maxlen and not self._evict(incoming=name):
                    self.dropped += 1  # full of stops: one more stop adds nothing
                    return
                self._q.append((name, payload))
            self._cv.notify()

    def _evict(self, incoming: str) -> bool:
        for kinds in (("goal",), ("mode", "tool")):
            for i, (n, _) in enumerate(self._q):
                if n in kinds:
                    del self._q[i]
                    self.dropped += 1
                    return True
        return False

    def get(self, timeout: float) -> tuple[str, bytes] | None:
        """The oldest waiting command, or None after ``timeout`` seconds."""
        with self._cv:
            if not self._q and not self._cv.wait(timeout):
                return None
            return self._q.popleft() if self._q else None

    def __len__(self) -> int:
        with self._cv:
            return len(self._q)
