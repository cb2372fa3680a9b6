"""`cbl chaos --case flood`: one certified actor floods its allowed keys, through the
secured router with one certificate per actor (cbl certs --actors 3, docs/security.md).

Two runs of the same small training (`cbl learner` and `cbl actors` with the profiles of
actor0 and actor1, each through a `cbl router` with the generated access control):
- **calm**: nothing else; it measures an actor's message rate r (transitions and count
  messages per second) and the learner's update rate;
- **flood**: a third peer holding actor2's certificate sends its own keys, transitions and
  counts, at 10 r for FLOOD_S seconds, while the learner limits each identity to 3 r
  (`--max-messages-per-s`, learner/rate_limit.py). Its transitions message repeats one
  seq, so past the first it stores nothing: what it costs is what the flood costs.
It passes when the learner's update rate over the flood (the FLOOD_S seconds from its first
updates) stays within 20% of the calm run's over the same seconds, the learner counted and
dropped the excess, and the two honest actors lost nothing and doubled nothing.
"""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from cbl_core import wire

from cbl.chaos.harness import METHOD, TASK, TrainRun, split_delivery_audit

FLOOD_FACTOR = 10.0  # times an actor's calm message rate
LIMIT_FACTOR = 3.0  # the learner's per-identity limit, in the same unit
MIN_LIMIT = 5.0  # messages per second: never a limit below what a slow actor's bursts reach
UPDATE_RATE_TOLERANCE = 0.2
ROWS = 8  # per transitions message, as an actor's (actors/actor_process.py publish_every)


def case_flood(run_dir: Path, quick: bool) -> dict:
    from cbl_core.zenoh_session import free_port

    from cbl.certs import make_certs, write_profiles

    flood_s, seconds = (15.0, 45.0) if quick else (30.0, 65.0)  # the learner's updates begin ~20 s in
    endpoint = f"tls/localhost:{free_port()}"
    certs = run_dir / "certs"
    make_certs(certs, actors=3)
    profiles = write_profiles(certs, endpoint, endpoint, actors=3)
    router = TrainRun(run_dir / "router", ["router", "--zenoh-config", profiles["router"], "--seconds", "900"],
                      log_name="router.log")
    try:
        time.sleep(2.0)
        calm = _run(run_dir / "calm", "calm", profiles, seconds, flood_s)
        if calm.get("error"):
            return {"error": calm["error"], "passed": False, "why": f"calm: {calm['error']}"}
        rate = calm["actor_messages_per_s"]
        limit = max(MIN_LIMIT, LIMIT_FACTOR * rate)
        flood = _run(run_dir / "flood", "flood", profiles, seconds, flood_s, limit=limit,
                     flood=(FLOOD_FACTOR * rate, flood_s))
    finally:
        router.kill()
    if flood.get("error"):
        return {"error": flood["error"], "passed": False, "why": f"flood: {flood['error']}"}
    ratio = flood["updates_per_s"] / calm["updates_per_s"] if calm["updates_per_s"] else None
    why = []
    for name, r in (("calm", calm), ("flood", flood)):
        if r["lost"] or r["duplicated"]:
            why.append(f"{name}: {r['lost']} lost, {r['duplicated']} doubled")
    if ratio is None or abs(ratio - 1.0) > UPDATE_RATE_TOLERANCE:
        why.append(f"update rate {flood['updates_per_s']:.1f}/s under the flood against {calm['updates_per_s']:.1f}/s")
    if not flood.get("rate_limited"):
        why.append("the learner dropped none of the flood")
    return {"actor_messages_per_s": round(rate, 2), "flood_messages_per_s": round(FLOOD_FACTOR * rate, 1),
            "limit_per_s": round(limit, 1), "flood_s": flood_s, "flood_sent": flood.get("flood_sent"),
            "rate_limited": flood.get("rate_limited"), "updates_per_s_calm": round(calm["updates_per_s"], 2),
            "updates_per_s_flood": round(flood["updates_per_s"], 2),
            "update_rate_ratio": None if ratio is None else round(ratio, 3),
            "lost": calm.get("lost", 0) + flood.get("lost", 0),
            "duplicated": calm.get("duplicated", 0) + flood.get("duplicated", 0),
            "passed": not why, "why": "; ".join(why)}


def _run(run_dir: Path, run: str, profiles: dict, seconds: float, window_s: float, limit: float | None = None,
         flood: tuple | None = None) -> dict:
    """One secured run: router already up, learner and two actors; optionally the flood,
    from the learner's first updates for `window_s`, over which the update rate is taken."""
    ldir = run_dir / "learner"
    extra = [] if limit is None else ["--max-messages-per-s", f"{limit:.3f}"]
    learner = TrainRun(ldir, ["learner", "--task", TASK, "--method", METHOD, "--run-dir", str(ldir), "--run", run,
                              "--zenoh-config", profiles["learner"], "--budget-seconds", str(seconds),
                              "--eval-episodes", "0", "--json", *extra], log_name="learner.log")
    actors = TrainRun(run_dir / "actors", ["actors", "--zenoh-config", profiles["actor-0"], "--zenoh-config",
                                           profiles["actor-1"], "--run", run, "--seed", "0",
                                           "--out", str(run_dir / "actors"), "--wait", "240", "--json"],
                      log_name="actors.log")
    flooder, rc, rc_actors = None, None, None
    try:
        if flood is not None:  # from the learner's first updates on: the window the rates compare
            learner.wait_until(lambda: len(_rows(ldir / "metrics.csv")) > 0, 300, "the first updates")
            # its own process at the lowest CPU priority: a peer on another host, so that what
            # is measured is the flood's cost to the learner's host (the router and the learner)
            flooder = subprocess.Popen([sys.executable, "-m", "cbl.chaos.flood", profiles["actor-2"], run, "actor2",
                                        str(flood[0]), str(flood[1])], stdout=subprocess.PIPE, text=True,
                                       preexec_fn=lambda: os.nice(19))
        rc = learner.wait(seconds + 300)
        rc_actors = actors.wait(120)
    finally:
        sent = None
        if flooder is not None:
            try:
                sent = int(flooder.communicate(timeout=flood[1] + 60)[0].strip().splitlines()[-1])
            except (subprocess.TimeoutExpired, ValueError, IndexError):
                flooder.kill()
        for p in (learner, actors):
            p.kill()
    if rc != 0 or rc_actors != 0:
        return {"error": f"learner exited {rc}, actors {rc_actors}: {learner.tail(1)} {actors.tail(1)}"}
    summary = json.loads((ldir / "summary.json").read_text())
    audit = split_delivery_audit(run_dir)
    if audit.get("error"):
        return {"error": audit["error"]}
    honest = [json.loads(f.read_text()) for f in sorted((run_dir / "actors" / "deliveries").glob("*.json"))]
    span = _sending_span(ldir / "metrics.csv")
    messages = sum(r["sent"] for r in honest) + summary["episodes"]  # transitions, and one count per episode
    rows_flood = ROWS if flood is not None else 0  # the flood's one stored message
    return {"updates_per_s": _update_rate(ldir / "metrics.csv", window_s),
            "actor_messages_per_s": messages / max(1e-9, span) / max(1, len(honest)),
            "lost": audit["lost"], "duplicated": audit["duplicated"] + abs(audit["rows_sent"] + rows_flood
                                                                            - audit["replay_rows"]),
            "flood_sent": sent,
            "rate_limited": summary.get("rate_limited")}


def _rows(metrics) -> list:
    """The metrics rows from the learner's first updates on."""
    try:
        with open(metrics) as f:
            return [r for r in csv.DictReader(f) if float(r["updates"]) > 0]
    except (OSError, ValueError, KeyError):
        return []


def _sending_span(metrics) -> float:
    """Seconds from the first metrics row with transitions to the last row."""
    try:
        with open(metrics) as f:
            rows = [r for r in csv.DictReader(f) if float(r["transitions"]) > 0]
    except (OSError, ValueError, KeyError):
        return 0.0
    return float(rows[-1]["time"]) - float(rows[0]["time"]) if len(rows) > 1 else 0.0


def _update_rate(metrics, window_s: float) -> float:
    """SAC updates per second over the `window_s` seconds after the learner's first updates
    (its rows every 2 s: the last row within the window)."""
    rows = _rows(metrics)
    if len(rows) < 2:
        return 0.0
    t0 = float(rows[0]["time"])
    inside = [r for r in rows if float(r["time"]) <= t0 + window_s] or rows[:2]
    last = inside[-1] if len(inside) > 1 else rows[1]
    return (float(last["updates"]) - float(rows[0]["updates"])) / max(1e-9, float(last["time"]) - t0)


class Flooder:
    """A certified peer sending its own keys at `rate` messages per second: one valid
    transitions message (the same seq each time) and its counts, by turns."""

    def __init__(self, profile: str, run: str, actor_id: str, rate: float, seconds: float):
        from cbl_core.transport import ZenohTransport

        self.transport = ZenohTransport(config_file=profile)
        self.rate, self.seconds, self.sent = rate, seconds, 0
        spec = self._policy_spec(run)
        n, obs, act = ROWS, int(spec["obs_dim"]), int(spec["act_dim"])
        rng = np.random.default_rng(0)
        self.payloads = [
            (self.transport.publisher(wire.key(run, "transitions", actor_id)), wire.encode(
                "transitions", actor_id, run=run, actor_id=actor_id, stream=time.time_ns(), seq=0,
                episode_ids=np.zeros(n, np.int64), weights_version=0,
                obs=rng.random((n, obs), np.float32), actions=rng.random((n, act), np.float32),
                rewards=rng.random(n, np.float32), next_obs=rng.random((n, obs), np.float32),
                dones=np.zeros(n, np.float32))),
            (self.transport.publisher(wire.key(run, "stats", "actor", actor_id), reliable=False), wire.encode(
                "actor_stats", actor_id, run=run, actor_id=actor_id, steps_per_s=1.0, paced_s=0.0,
                weights_version=0, weights_received=0, weights_latency_s=0.0,
                **dict.fromkeys(wire.EPISODE_COUNTS, 0)))]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._flood, name="flood", daemon=True)

    def _policy_spec(self, run: str) -> dict:
        for payload in self.transport.query(wire.key(run, "run_config"), timeout=10.0):
            return wire.decode(payload, "run_config")["policy_spec"]
        raise RuntimeError("the learner did not serve the run's configuration to the flooder")

    def start(self) -> None:
        self._thread.start()

    def _flood(self) -> None:
        t0 = time.monotonic()
        while not self._stop.is_set() and time.monotonic() - t0 < self.seconds:
            put, payload = self.payloads[self.sent % 2]
            put(payload)
            self.sent += 1
            # paced to the rate on average: sleep until this message's slot
            delay = t0 + self.sent / self.rate - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)

    def wait(self) -> None:
        self._thread.join(timeout=self.seconds + 30)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.transport.close()


def main(argv: list) -> int:
    """`python -m cbl.chaos.flood PROFILE RUN ACTOR_ID RATE SECONDS`: flood, then print the
    number of messages sent."""
    profile, run, actor_id, rate, seconds = argv
    flooder = Flooder(profile, run, actor_id, float(rate), float(seconds))
    flooder.start()
    flooder.wait()
    flooder.stop()
    print(flooder.sent, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
