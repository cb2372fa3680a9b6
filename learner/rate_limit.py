"""The learner's per-identity rate limit: what one certified peer may cost it.

The replay and the spools bound memory; this bounds time. Each message the learner's
subscribers receive is charged to its sender's identity (cbl_core.identity.identity_of: an
actor and its restarts are one), before it is decoded. An identity that has sent more than
`max_per_s` messages per second averaged over the last `window_s` seconds has the excess
counted and dropped (RejectCounter reason "over its rate limit"). An honest actor loses
nothing by it: a dropped transitions message is not acknowledged, so its spool sends it
again (cbl_core.delivery).

The default (RunConfig.max_messages_per_s, 100 per second) is about 12 times what an actor
sends: at most 8 transitions to a message and one count message per episode, 8 messages per
second on the simple push (`cbl chaos --case flood`'s calm run, 2026-12-25).
"""
from __future__ import annotations

import threading
import time
from collections import deque

WINDOW_S = 5.0
MAX_TRACKED = 4096  # identities followed at once; idle ones are forgotten past it


class IdentityRateLimit:
    def __init__(self, max_per_s: float | None, window_s: float = WINDOW_S, clock=time.monotonic):
        """`max_per_s`: messages per second each identity may send (None: no limit)."""
        if max_per_s is not None and not max_per_s > 0:
            raise ValueError(f"the rate limit must be positive, got {max_per_s}")
        self.max_per_s, self.window_s, self.clock = max_per_s, float(window_s), clock
        self._cap = None if max_per_s is None else max(1, int(max_per_s * window_s))
        self._sent: dict = {}  # identity -> deque of admitted messages' times within the window
        self._lock = threading.Lock()
        self.dropped = 0

    def admit(self, identity: str) -> bool:
        """Whether a message of `identity`, arriving now, is within its limit."""
        if self._cap is None:
            return True
        now = self.clock()
        with self._lock:
            times = self._sent.get(identity)
            if times is None:
                if len(self._sent) >= MAX_TRACKED:
                    self._forget_idle(now)
                times = self._sent[identity] = deque()
            while times and times[0] <= now - self.window_s:
                times.popleft()
            if len(times) >= self._cap:
                self.dropped += 1
                return False
            times.append(now)
            return True

    def _forget_idle(self, now: float) -> None:
        for identity in [i for i, t in self._sent.items() if not t or t[-1] <= now - self.window_s]:
            del self._sent[identity]
