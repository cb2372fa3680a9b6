"""Delivery of transitions from actors to the learner: nothing an actor finished is lost
across a learner crash or a cut link, and nothing is stored twice.

The protocol (docs/wire-protocol.md, "Delivery"):
- every `transitions` message an actor sends carries its `stream` (the sender process's
  start time in microseconds) and its sequence number `seq` (0, 1, 2, ... per stream);
- the learner stores a message only when its seq is the next one of its actor's newest
  stream (`Ledger.admit`): one at or below the last stored is a duplicate, one past the next is
  out of order (one before it was lost); both are counted and dropped;
- the learner broadcasts `acks` about once a second: per actor, `stored` (the highest
  contiguous seq in its replay) and `acked` (the highest stored *and checkpointed*, which
  survives a learner crash), with the stream they belong to;
- the actor keeps every message until it is acked (`Spool`, bounded: past the bound the
  oldest message goes, and is counted), and sends again, in order, every message past
  `stored` that should have arrived by the time the ack was sent (go-back-N). A learner
  that restarts from its newest checkpoint reports that checkpoint's `stored`; the spools
  redeliver the rest.

`Spool` and `Ledger` are plain bookkeeping, with no transport and no clock of their own,
so that they are tested alone. `TransitionSender` is a sender's side on a transport (the
actors' and the bridge's); the learner wires the `Ledger` itself.
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict
from typing import Callable

from . import wire
from .waiting import wait_until

# Messages an actor keeps until acked: at 8 transitions a message, 16384 messages are
# about 131,000 transitions, 14 minutes of plain SAC's 150 per second on these machines
# (its 20-float observations make a message about 1.5 kB: 25 MB), and hours of SAC-GMM's.
SPOOL_MESSAGES = 16384
# s: a message sent this long before an ack that does not count it was lost. Acks come
# about every second; loopback and a LAN deliver in milliseconds.
RESEND_AFTER = 3.0
# s an actor told to stop waits for the learner to store what it sent (the learner drains
# its queue for up to learner.training_loop.DRAIN_S before its last checkpoint)
DRAIN_TIMEOUT = 8.0


class Spool:
    """The sender's half: sequence numbers, the unacked messages, and what to send again."""

    def __init__(self, limit: int = SPOOL_MESSAGES):
        if limit < 1:
            raise ValueError(f"the spool must hold at least 1 message, got {limit}")
        self.limit = limit
        self.next_seq = 0
        self.dropped = 0  # messages pushed out past the bound before their ack
        self.resent = 0
        self.acks = 0  # acks received
        self._items: OrderedDict = OrderedDict()  # seq -> [payload, monotonic time last sent]
        self._ack = None  # (acked, stored, time the ack arrived)
        self.stored = self.acked = -1  # as the newest ack said
        self._lock = threading.Lock()  # acks arrive on the transport's thread

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def add(self, payload: bytes, now: float) -> None:
        """Keep the message of seq `next_seq` (the payload must carry it), sent at `now`."""
        with self._lock:
            self._items[self.next_seq] = [payload, now]
            self.next_seq += 1
            while len(self._items) > self.limit:
                self._items.popitem(last=False)
                self.dropped += 1

    def on_ack(self, acked: int, stored: int, now: float) -> None:
        """The learner's ack for this sender: drop what is safe, note what it has."""
        with self._lock:
            for seq in [s for s in self._items if s <= acked]:
                del self._items[seq]
            self._ack = (acked, stored, now)
            self.stored, self.acked = stored, acked
            self.acks += 1

    def due(self, now: float, resend_after: float = RESEND_AFTER) -> list:
        """Payloads to send again, in order: all those past the newest ack's `stored` once
        the first of them was sent `resend_after` before that ack arrived. Each call after
        an ack answers once; their send times become `now`."""
        with self._lock:
            if self._ack is None:
                return []
            _, stored, at = self._ack
            later = [s for s in self._items if s > stored]
            if not later or self._items[later[0]][1] > at - resend_after:
                return []
            self._ack = None
            out = []
            for s in later:
                self._items[s][1] = now
                out.append(self._items[s][0])
            self.resent += len(out)
            return out


class Ledger:
    """The learner's half: per actor id, its sender's stream and the highest contiguous seq
    stored, and checkpointed. A stream is one sender process (`TransitionSender.stream`):
    a later process under the same id (an actor restarted by hand, a resumed run's
    supervisor) starts a new sequence from 0, and the older stream's messages are stale."""

    def __init__(self):
        self.stored: dict = {}
        self.acked: dict = {}
        self.streams: dict = {}
        self.duplicates = 0  # at or below the stored seq, or of an older stream
        self.out_of_order = 0

    def admit(self, actor_id: str, stream: int, seq: int) -> bool:
        """Store this message? Only the next seq of its actor's newest stream is."""
        known = self.streams.get(actor_id)
        if known is None or stream > known:
            self.streams[actor_id], self.stored[actor_id] = stream, -1
            self.acked.pop(actor_id, None)
        elif stream < known:
            self.duplicates += 1
            return False
        last = self.stored[actor_id]
        if seq <= last:
            self.duplicates += 1
            return False
        if seq > last + 1:
            self.out_of_order += 1
            return False
        self.stored[actor_id] = seq
        return True

    def snapshot(self) -> dict:
        """What a checkpoint saves with the replay: {"stored", "streams"}."""
        return {"stored": dict(self.stored), "streams": dict(self.streams)}

    def checkpointed(self, snap: dict) -> None:
        """`snap` (taken with the checkpoint's replay) is now on disk."""
        for a, seq in snap["stored"].items():
            if self.streams.get(a) == snap["streams"].get(a):
                self.acked[a] = seq

    def restore(self, snap: dict) -> None:
        """A learner resumed from a checkpoint holding `snap`: it has what it saved."""
        stored, streams = snap.get("stored", {}), snap.get("streams", {})
        self.streams = {str(a): int(streams[a]) for a in stored if a in streams}
        self.stored = {a: int(stored[a]) for a in self.streams}
        self.acked = dict(self.stored)

    def acks(self) -> tuple[dict, dict, dict]:
        return dict(self.acked), dict(self.stored), dict(self.streams)


class TransitionSender:
    """`cbl/<run>/transitions/<actor_id>` with its spool: `send(encode)` numbers and sends a
    message (encode(stream, seq) -> bytes) after what the newest ack says the learner lacks."""

    def __init__(self, transport, run: str, actor_id: str, rejects: wire.RejectCounter,
                 limit: int = SPOOL_MESSAGES, resend_after: float = RESEND_AFTER, subscribe_acks: bool = True):
        self.run, self.actor_id, self.rejects, self.resend_after = run, actor_id, rejects, resend_after
        self.spool = Spool(limit)
        # this process's stream: later than any earlier process's under the same id
        self.stream = time.time_ns() // 1000
        self._put = transport.publisher(wire.key(run, "transitions", actor_id))
        if subscribe_acks:  # else whoever holds many senders decodes each ack once (`on_acks`)
            transport.subscribe(wire.key(run, "acks"), self._on_acks)

    def _on_acks(self, key: str, payload: bytes) -> None:
        m = self.rejects.decode(payload, "acks", "learner", run=self.run)
        if m is not None:
            self.on_acks(m)

    def on_acks(self, m) -> None:
        """A decoded `acks` message: what it says of this sender goes to the spool."""
        # a sender it has not heard of (or an older process under this id): nothing stored
        mine = m["streams"].get(self.actor_id) == self.stream
        acked, stored = (m["acked"].get(self.actor_id, -1), m["stored"].get(self.actor_id, -1)) if mine else (-1, -1)
        if not acked <= stored < self.spool.next_seq:  # a forged or foreign ack would empty the spool
            self.rejects.reject("learner", "acks", "acks what was never sent")
            return
        self.spool.on_ack(acked, stored, time.monotonic())

    def redeliver(self) -> int:
        """Send again, in order, what the newest ack says the learner lacks."""
        due = self.spool.due(time.monotonic(), self.resend_after)
        for payload in due:
            self._put(payload)
        return len(due)

    def send(self, encode: Callable[[int, int], bytes]) -> None:
        self.redeliver()
        payload = encode(self.stream, self.spool.next_seq)
        self.spool.add(payload, time.monotonic())
        self._put(payload)

    def drain(self, timeout: float = DRAIN_TIMEOUT) -> bool:
        """At the end of a run: until the learner has stored every message sent (its acks
        say so), sending again what it lacks, or `timeout` s. True when it has all."""
        return wait_until(lambda: self.spool.stored >= self.spool.next_seq - 1, timeout, poll_s=0.05,
                          on_poll=self.redeliver)

    def record(self) -> dict:
        """What this sender delivered: `sent` messages (seqs 0 .. sent-1), the learner's
        newest `stored` and `acked`, and the spool's counters."""
        s = self.spool
        return {"actor_id": self.actor_id, "stream": self.stream, "spool_limit": s.limit, "sent": s.next_seq,
                "stored": s.stored, "acked": s.acked,
                "unacked": len(s), "dropped": s.dropped, "resent": s.resent, "acks": s.acks}
