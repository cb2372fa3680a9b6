"""The load of `cbl bench scale`: many simulated actors in one process, no simulator.

Each simulated actor is what the learner sees of a real one, through the real wire and
delivery code: a `TransitionSender` (its stream, seq numbers and spool, sending again what
the acks say is missing), encoded `transitions` messages of 8 rows at its rate, an
`actor_stats` message per simulated episode, and its liveliness token. The actors share
Zenoh sessions, `per_session` to a session (a real actor has one of its own, so a session
here stands for a host of that many actors): each session subscribes once to the acks,
decoded once and handed to each of its senders, and once to the weights, of which one
delivery in `sessions` is decoded (its publish-to-decode latency), so that the load
generator does not eat the cores the learner needs.

Run as a process of its own (`python -m cbl.bench.scale_load ARGS`, by cbl/bench/scale.py),
so that its CPU is measured apart from the learner's; it prints one JSON line.
"""
from __future__ import annotations

import argparse
import heapq
import json
import os
import resource
import sys
import threading
import time

import numpy as np

from cbl_core import wire
from cbl_core.delivery import TransitionSender
from cbl_core.transport import ZenohTransport

ROWS = 8  # transitions per message, as a real actor's (actors/actor_process.py publish_every)
EPISODE_ROWS = 10  # transitions per simulated episode: one actor_stats message each
DRAIN_S = 20.0  # s, at the end, for the learner to store what the actors sent


def cpu_s(pid: int | None = None) -> float:
    """User + system CPU seconds of a process (all its threads) so far."""
    if pid is None:
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


class Host:
    """One Zenoh session and the simulated actors on it."""

    def __init__(self, connect: str, run: str, ids: list, counters: dict, mode: str = "peer"):
        self.run, self.counters = run, counters
        self.transport = ZenohTransport(connect=[connect], mode=mode)
        self.rejects = wire.RejectCounter()
        self.senders = [TransitionSender(self.transport, run, aid, self.rejects, subscribe_acks=False) for aid in ids]
        self.stats = [self.transport.publisher(wire.key(run, "stats", "actor", aid), reliable=False) for aid in ids]
        for aid in ids:
            self.transport.token(wire.key(run, "alive", "actor", aid))
        self.transport.subscribe(wire.key(run, "acks"), self._on_acks)
        self.transport.subscribe(wire.key(run, "weights"), self._on_weights)

    def _on_acks(self, key: str, payload: bytes) -> None:
        m = self.rejects.decode(payload, "acks", "learner", run=self.run)
        with self.counters["lock"]:
            self.counters["acks"] += 1
            self.counters["ack_bytes"] += len(payload)
        if m is not None:
            for s in self.senders:
                s.on_acks(m)

    def _on_weights(self, key: str, payload: bytes) -> None:
        c = self.counters
        with c["lock"]:
            c["weights"] += 1
            c["weight_bytes"] += len(payload)
            decode = c["weights"] % c["decode_every"] == 0
        if decode:
            m = self.rejects.decode(payload, "weights", "learner", run=self.run)
            if m is not None:
                with c["lock"]:
                    c["latency_s"].append(time.time() - float(m["sent_at"]))


def policy_spec(transport, run: str, timeout: float = 30.0) -> dict:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:  # a new session sees the queryable a moment after it connects
        for payload in transport.query(wire.key(run, "run_config"), timeout=2.0):
            return wire.decode(payload, "run_config")["policy_spec"]
        time.sleep(0.2)
    raise RuntimeError("the learner did not serve the run's configuration")


def status(transport, run: str) -> dict | None:
    for payload in transport.query(wire.key(run, "status"), timeout=5.0):
        return wire.decode(payload, "learner_status").fields
    return None


def run_load(connect: str, run: str, actors: int, rate: float, seconds: float, warmup: float, per_session: int,
             learner_pid: int | None = None, router_pid: int | None = None, seed: int = 0,
             mode: str = "peer") -> dict:
    """`mode`: the sessions' Zenoh mode: "peer" as the actors' own, or "client", which keeps
    every message on the link it connected (through a router: peers would find the learner
    by gossip and link to it directly)."""
    # Each session holds sockets and shared-memory segments: a process of 128 sessions passes
    # the usual soft limit of 1024 open files (a real actor host holds one session a process).
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < hard:
        resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    counters = {"lock": threading.Lock(), "acks": 0, "ack_bytes": 0, "weights": 0, "weight_bytes": 0,
                "latency_s": [], "decode_every": max(1, -(-actors // per_session))}
    ids = [f"sim{i}" for i in range(actors)]
    hosts = [Host(connect, run, ids[i:i + per_session], counters, mode) for i in range(0, actors, per_session)]
    senders = [s for h in hosts for s in h.senders]
    stats = [p for h in hosts for p in h.stats]
    spec = policy_spec(hosts[0].transport, run)
    rng = np.random.default_rng(seed)
    obs_dim, act_dim = int(spec["obs_dim"]), int(spec["act_dim"])
    arrays = dict(episode_ids=np.zeros(ROWS, np.int64), obs=rng.random((ROWS, obs_dim), np.float32),
                  actions=rng.uniform(-1, 1, (ROWS, act_dim)).astype(np.float32),
                  rewards=rng.random(ROWS, np.float32), next_obs=rng.random((ROWS, obs_dim), np.float32),
                  dones=np.zeros(ROWS, np.float32))
    rows = [0] * actors
    period = ROWS / rate
    t_start = time.monotonic()
    t_window, t_end = t_start + warmup, t_start + warmup + seconds
    heap = [(t_start + rng.uniform(0, period), i) for i in range(actors)]
    heapq.heapify(heap)
    window, max_spool, next_sample, late = None, 0, t_start, 0
    while True:
        now = time.monotonic()
        if window is None and now >= t_window:
            window = {"t": now, "rows": sum(rows), "stored": _stored_rows(senders), "cpu": cpu_s(),
                      "status": status(hosts[0].transport, run),
                      "learner_cpu": cpu_s(learner_pid) if learner_pid else None,
                      "router_cpu": cpu_s(router_pid) if router_pid else None, "rss": [],
                      "acks": counters["acks"], "ack_bytes": counters["ack_bytes"],
                      "weights": counters["weights"], "weight_bytes": counters["weight_bytes"],
                      "latency_n": len(counters["latency_s"])}
        if now >= t_end:
            break
        if now >= next_sample:
            next_sample = now + 0.5
            max_spool = max(max_spool, max(len(s.spool) for s in senders))
            if window is not None and learner_pid:
                window["rss"].append(rss_mib(learner_pid))
        due, i = heap[0]
        if due > now:
            time.sleep(min(due - now, 0.005))
            continue
        # a late actor sends once and goes on from now, as a real one would (no burst to catch up)
        heapq.heapreplace(heap, (max(due + period, now), i))
        if now - due > period:
            late += 1
        aid = ids[i]
        senders[i].send(lambda stream, seq: wire.encode(
            "transitions", aid, run=run, actor_id=aid, stream=stream, seq=seq, weights_version=0, **arrays))
        before, rows[i] = rows[i], rows[i] + ROWS
        if rows[i] // EPISODE_ROWS > before // EPISODE_ROWS:
            ep = rows[i] // EPISODE_ROWS
            stats[i](wire.encode("actor_stats", aid, run=run, actor_id=aid, steps_per_s=rate, paced_s=0.0,
                                 weights_version=0, weights_received=0, weights_latency_s=0.0,
                                 **dict.fromkeys(wire.EPISODE_COUNTS, 0) | {"episodes": ep, "steps": rows[i]}))
    end = {"t": time.monotonic(), "rows": sum(rows), "stored": _stored_rows(senders), "cpu": cpu_s(),
           "status": status(hosts[0].transport, run),
           "learner_cpu": cpu_s(learner_pid) if learner_pid else None,
           "router_cpu": cpu_s(router_pid) if router_pid else None}
    # The end: nothing more is offered; every sender waits for the learner to have it all.
    t_drain = time.monotonic()
    while time.monotonic() - t_drain < DRAIN_S and any(s.spool.stored < s.spool.next_seq - 1 for s in senders):
        for s in senders:
            s.redeliver()
        time.sleep(0.1)
    result = _report(window, end, counters, senders, actors, rate, per_session, len(hosts), max_spool, late)
    result["rejected"] = sum(h.rejects.total for h in hosts)  # of the learner's messages: 0 when all is well
    for h in hosts:
        h.transport.close()
    return result


def _stored_rows(senders: list) -> int:
    """Transitions the learner has stored, by its newest acks (about a second old)."""
    return sum((s.spool.stored + 1) * ROWS for s in senders)


def _report(w: dict, e: dict, counters: dict, senders: list, actors: int, rate: float, per_session: int,
            sessions: int, max_spool: int, late: int) -> dict:
    span = e["t"] - w["t"]
    s0, s1 = w["status"] or {}, e["status"] or {}
    lat = np.array(counters["latency_s"][w["latency_n"]:]) * 1000.0

    def per_s(a, b):
        return None if a is None or b is None else (b - a) / span

    acks = counters["acks"] - w["acks"]
    return {
        "actors": actors, "rate": rate, "per_session": per_session, "sessions": sessions, "window_s": round(span, 2),
        "offered_per_s": (e["rows"] - w["rows"]) / span, "nominal_per_s": actors * rate,
        "stored_per_s": per_s(s0.get("transitions"), s1.get("transitions")),  # by the learner's status
        "acked_per_s": (e["stored"] - w["stored"]) / span,  # by the acks (a second behind, a message a step)
        # what was sent and not yet in the replay when the window closed, in seconds of load
        "backlog_s": (e["rows"] - s1["transitions"]) / max(1e-9, (e["rows"] - w["rows"]) / span)
        if "transitions" in s1 else None,
        "updates_per_s": per_s(s0.get("updates"), s1.get("updates")),
        "ack_bytes": (counters["ack_bytes"] - w["ack_bytes"]) / acks if acks else None,
        "acks_per_s": acks / span / sessions,
        "weights_bytes_per_s": (counters["weight_bytes"] - w["weight_bytes"]) / span,
        "weights_latency_ms": {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99)),
                               "n": int(lat.size)} if lat.size else None,
        "learner_cores": per_s(w["learner_cpu"], e["learner_cpu"]),
        "router_cores": per_s(w["router_cpu"], e["router_cpu"]),
        "load_cores": (e["cpu"] - w["cpu"]) / span,
        "learner_rss_mib": max(w["rss"]) if w["rss"] else None,
        "max_spool": max_spool, "late_sends": late,
        "sent_messages": sum(s.spool.next_seq for s in senders),
        "unstored_messages": sum(max(0, s.spool.next_seq - 1 - s.spool.stored) for s in senders),
        "actors_short": sum(s.spool.stored < s.spool.next_seq - 1 for s in senders),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--actors", type=int, required=True)
    p.add_argument("--rate", type=float, required=True, help="transitions per second per actor")
    p.add_argument("--seconds", type=float, required=True, help="the measured window")
    p.add_argument("--warmup", type=float, default=5.0)
    p.add_argument("--per-session", type=int, default=8)
    p.add_argument("--learner-pid", type=int)
    p.add_argument("--router-pid", type=int)
    p.add_argument("--mode", choices=("peer", "client"), default="peer")
    a = p.parse_args(argv)
    print(json.dumps(run_load(a.connect, a.run, a.actors, a.rate, a.seconds, a.warmup, a.per_session,
                              a.learner_pid, a.router_pid, mode=a.mode)), flush=True)
    return 0


if __name__ == "__main__":
    code = 1
    try:
        code = main()
    except Exception:  # noqa: BLE001 - reported to the bench, which says which count failed
        import traceback
        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        # zenoh's Python binding can leave a callback thread that interpreter shutdown
        # would wait on for ever (seen after a failure): exit at once.
        os._exit(code)
