"""`cbl bench scale`: how many actors one learner serves.

For each actor count, a real learner (`cbl learner`, its own process, listening on
loopback) takes the load of that many simulated actors (cbl/bench/scale_load.py: the real
wire and delivery code, no simulator, in a process of its own), either connected to the
learner directly (`direct`, peer to peer) or through a `cbl router` (`router`). Over a
window of `seconds` after a warm-up it reports, per count:
- transitions stored per second against those offered (and nominal: actors x rate);
- the learner's SAC updates per second;
- the acks' size and what computing and encoding one costs (`ack_cost_ms`, this
  process, the learner's own code on a ledger of that many actors);
- the weight broadcasts' bytes per second received and their publish-to-decode latency;
- the learner's, the router's and the load generator's CPU (in cores) and the learner's
  resident memory;
- the largest spool of any actor, and what was not stored at the end.

The learner, the router and the load generator share this machine's cores: their CPU
stands beside each other so that the reader can tell whose limit was reached.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cbl_core.errors import CBLError
from cbl_core.zenoh_session import free_local_endpoint

# The learner keeps up when it stores at least this share of what is offered over the
# window, is at most MAX_BACKLOG_S of load behind when the window closes, and has stored
# everything once the load stops.
INGEST_KEPT, MAX_BACKLOG_S = 0.95, 2.0
# Below this share of its nominal load offered, a count measures the load generator, not the
# learner: it neither serves nor breaks the learner.
OFFERED_KEPT = 0.9
WARMUP_S = 5.0  # s of load before the window opens
LEARNER_READY_S = 180.0


def ack_cost_ms(actors: int, repeats: int = 20) -> float:
    """ms to take and encode one `acks` message of `actors` ids (Learner.publish_acks)."""
    from cbl_core import wire
    from cbl_core.delivery import Ledger

    ledger = Ledger()
    for i in range(actors):
        ledger.admit(f"sim{i}", 1_700_000_000_000_000 + i, 0)
    t = time.perf_counter()
    for _ in range(repeats):
        acked, stored, streams = ledger.acks()
        wire.encode("acks", "learner", run="scale", stored=stored, acked=acked, streams=streams)
    return (time.perf_counter() - t) / repeats * 1000.0


def _cbl(args: list, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cbl", *args], stdout=subprocess.DEVNULL,
                            stderr=open(log, "w"), start_new_session=True)


def _stop(p: subprocess.Popen | None) -> None:
    if p is not None and p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(timeout=10)


def _wait_ready(connect: str, run: str, learner: subprocess.Popen, log: Path) -> None:
    from cbl_core.transport import ZenohTransport
    from cbl_core import wire

    t = ZenohTransport(connect=[connect])
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < LEARNER_READY_S:
            if learner.poll() is not None:
                raise CBLError(f"the learner exited {learner.returncode}: {log.read_text().strip()[-300:]}")
            if t.query(wire.key(run, "run_config"), timeout=1.0):
                return
            time.sleep(0.5)
        raise CBLError(f"the learner did not serve its run within {LEARNER_READY_S:.0f} s")
    finally:
        t.close()


def scale_point(actors: int, seconds: float, rate: float, via: str, per_session: int, task: str, method: str,
                work: Path) -> dict:
    """One actor count against a fresh learner (and router)."""
    run, ldir = f"scale{actors}{via}", work / f"{via}-{actors}"
    ldir.mkdir(parents=True, exist_ok=True)
    learner_ep = free_local_endpoint()
    router = learner = None
    try:
        args = ["learner", "--task", task, "--method", method, "--run-dir", str(ldir / "learner"), "--run", run,
                "--listen", learner_ep, "--budget-seconds", str(int(seconds + WARMUP_S + 600)),
                "--eval-episodes", "0", "--json"]
        connect = learner_ep
        if via == "router":
            connect = free_local_endpoint()
            router = _cbl(["router", "--listen", connect, "--seconds", str(int(seconds + 900))], ldir / "router.log")
            time.sleep(1.0)
            args += ["--connect", connect]
        learner = _cbl(args, ldir / "learner.log")
        _wait_ready(connect, run, learner, ldir / "learner.log")
        cmd = [sys.executable, "-m", "cbl.bench.scale_load", "--connect", connect, "--run", run,
               "--actors", str(actors), "--rate", str(rate), "--seconds", str(seconds), "--warmup", str(WARMUP_S),
               "--per-session", str(per_session), "--learner-pid", str(learner.pid)]
        if router is not None:  # client sessions: every message through the router
            cmd += ["--router-pid", str(router.pid), "--mode", "client"]
        try:
            load = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + WARMUP_S + 300)
        except subprocess.TimeoutExpired:
            raise CBLError(f"the load generator of {actors} actors ({via}) did not finish") from None
        if load.returncode != 0 or not load.stdout.strip():
            raise CBLError(f"the load generator of {actors} actors ({via}) failed: {load.stderr.strip()[-300:]}")
        row = json.loads(load.stdout.strip().splitlines()[-1])
    finally:
        _stop(learner)
        _stop(router)
    row.update(via=via, ack_cost_ms=ack_cost_ms(actors))
    return classify(row)


def classify(row: dict) -> dict:
    """`offered_ok`: the load generator offered the count's load (at least OFFERED_KEPT of
    nominal); `kept_up`: the learner stored it (INGEST_KEPT, MAX_BACKLOG_S, nothing lost)."""
    row["offered_ok"] = bool(row["offered_per_s"] >= OFFERED_KEPT * row["nominal_per_s"])
    row["kept_up"] = bool(row["stored_per_s"] is not None and row["offered_per_s"] > 0
                          and row["stored_per_s"] >= INGEST_KEPT * row["offered_per_s"]
                          and (row["backlog_s"] or 0.0) <= MAX_BACKLOG_S and row["unstored_messages"] == 0)
    return row


def bench_scale(actor_counts: list, seconds: float, rate: float = 25.0, vias=("direct", "router"),
                per_session: int = 8, task: str = "CBL-CubePushSimple-v0", method: str = "sac-gmm-hap",
                progress: bool = True) -> dict:
    rows = []
    with tempfile.TemporaryDirectory(prefix="cbl-scale-") as work:
        for via in vias:
            for n in actor_counts:
                if progress:
                    print(f"[scale] {via}: {n} actors at {rate:g} transitions/s for {seconds:g} s", file=sys.stderr)
                try:
                    rows.append(scale_point(n, seconds, rate, via, per_session, task, method, Path(work)))
                except CBLError as e:  # a count the system could not run at all is a result too
                    rows.append({"via": via, "actors": n, "error": " ".join(str(e).split())[-300:],
                                 "kept_up": False, "offered_ok": False})
                if progress:
                    r = rows[-1]
                    print(f"[scale]   {r['error']}" if "error" in r else
                          f"[scale]   stored {r['stored_per_s'] or 0:.0f}/s of {r['offered_per_s']:.0f}/s offered, "
                          f"learner {r['learner_cores'] or 0:.2f} cores, load {r['load_cores']:.2f}", file=sys.stderr)
    return {"task": task, "method": method, "rate": rate, "seconds": seconds, "per_session": per_session,
            "cores": os.cpu_count(), "rows": rows, "verdict": verdicts(rows, rate)}


def verdicts(rows: list, rate: float) -> dict:
    """Per route: the most actors the learner kept up with, and what ran out first past it."""
    out = {}
    for via in sorted({r["via"] for r in rows}):
        mine = sorted((r for r in rows if r["via"] == via), key=lambda r: r["actors"])
        measured = [r for r in mine if r["offered_ok"]]
        kept = [r for r in measured if r["kept_up"]]
        broke = next((r for r in measured if not r["kept_up"]), None)
        unreached = [r for r in mine if not r["offered_ok"]]
        served = kept[-1]["actors"] if kept else 0
        line = f"one learner serves {served} actors at {rate:g} transitions/s each ({via})"
        if broke is not None:
            line += f"; at {broke['actors']} it stored {broke['stored_per_s'] or 0:.0f}/s of " \
                    f"{broke['offered_per_s']:.0f}/s offered: {_first_limit(broke)}"
        elif measured:
            line += f"; no count measured broke it (the largest: {measured[-1]['actors']})"
        if unreached:
            r = unreached[0]
            why = r["error"] if "error" in r else \
                f"it offered {r['offered_per_s']:.0f}/s of {r['nominal_per_s']:.0f}/s on {r['load_cores']:.2f} cores"
            line += f"; from {r['actors']} actors on, the load generator could not make the load ({why})"
        out[via] = {"served": served, "broke_at": None if broke is None else broke["actors"],
                    "load_limit_at": unreached[0]["actors"] if unreached else None, "line": line}
    return out


def _first_limit(r: dict) -> str:
    """Whose CPU ran out: a process near a whole core is the one the others waited on."""
    cores = {"the learner": r["learner_cores"] or 0.0, "the load generator": r["load_cores"] or 0.0,
             "the router": r["router_cores"] or 0.0}
    who, used = max(cores.items(), key=lambda kv: kv[1])
    if r["offered_per_s"] < 0.95 * r["nominal_per_s"]:
        return (f"the load generator could not offer its nominal {r['nominal_per_s']:.0f}/s "
                f"({r['load_cores']:.2f} cores); {who} used the most CPU ({used:.2f} cores)")
    return f"{who} used {used:.2f} cores (learner {cores['the learner']:.2f}, load {cores['the load generator']:.2f}, " \
           f"router {cores['the router']:.2f})"


def report_lines(res: dict) -> list:
    head = (f"{'via':7s} {'actors':>6s} {'offered/s':>9s} {'stored/s':>9s} {'updates/s':>9s} {'ack B':>7s} "
            f"{'ack ms':>7s} {'w kB/s':>7s} {'lat p50/p99 ms':>15s} {'learner':>7s} {'router':>6s} {'load':>5s} "
            f"{'RSS MiB':>7s} {'spool':>5s} {'behind s':>8s} {'unstored':>8s}")
    lines = [f"cbl bench scale: {res['task']} {res['method']}, {res['rate']:g} transitions/s per actor, "
             f"{res['seconds']:g} s windows, {res['per_session']} actors per Zenoh session, {res['cores']} cores", head]
    for r in res["rows"]:
        if "error" in r:
            lines.append(f"{r['via']:7s} {r['actors']:6d} failed: {r['error']}")
            continue
        lat = r["weights_latency_ms"]
        lat_s = f"{lat['median']:.1f}/{lat['p99']:.1f}" if lat else "-"
        lines.append(
            f"{r['via']:7s} {r['actors']:6d} {r['offered_per_s']:9.0f} {r['stored_per_s'] or 0:9.0f} "
            f"{r['updates_per_s'] or 0:9.1f} {r['ack_bytes'] or 0:7.0f} {r['ack_cost_ms']:7.3f} "
            f"{r['weights_bytes_per_s'] / 1000:7.1f} {lat_s:>15s} {r['learner_cores'] or 0:7.2f} "
            f"{r['router_cores'] or 0:6.2f} {r['load_cores']:5.2f} {r['learner_rss_mib'] or 0:7.0f} "
            f"{r['max_spool']:5d} {r['backlog_s'] if r['backlog_s'] is not None else float('nan'):8.2f} "
            f"{r['unstored_messages']:8d}")
    lines += [v["line"] for v in res["verdict"].values()]
    return lines


def plot_scale(res: dict, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(10, 7))
    for via, style in (("direct", "o-"), ("router", "s--")):
        # (a count whose load the generator could not make says nothing of the learner)
        rows = sorted((r for r in res["rows"] if r["via"] == via and r.get("offered_ok")), key=lambda r: r["actors"])
        if not rows:
            continue
        n = [r["actors"] for r in rows]
        ax[0, 0].plot(n, [r["stored_per_s"] or 0 for r in rows], style, label=f"stored ({via})")
        ax[0, 0].plot(n, [r["offered_per_s"] for r in rows], style, alpha=0.35, label=f"offered ({via})")
        ax[0, 1].plot(n, [r["updates_per_s"] or 0 for r in rows], style, label=via)
        ax[1, 0].plot(n, [r["learner_cores"] or 0 for r in rows], style, label=f"learner ({via})")
        ax[1, 0].plot(n, [r["load_cores"] for r in rows], style, alpha=0.35, label=f"load generator ({via})")
        ax[1, 1].plot(n, [(r["weights_latency_ms"] or {}).get("p99", float("nan")) for r in rows], style,
                      label=f"p99 ({via})")
        ax[1, 1].plot(n, [(r["weights_latency_ms"] or {}).get("median", float("nan")) for r in rows], style,
                      alpha=0.35, label=f"median ({via})")
    titles = ("transitions/s", "SAC updates/s", "CPU (cores)", "weights publish-to-decode (ms)")
    for a in (ax[0, 0], ax[1, 1]):  # log where there is something to draw (a short run may have no broadcast)
        if any(y > 0 for line in a.get_lines() for y in line.get_ydata() if y == y):
            a.set_yscale("log")
    for a, title in zip(ax.flat, titles):
        a.set_xscale("log", base=2)
        a.set_xlabel("simulated actors")
        a.set_title(title)
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle(f"One learner, {res['rate']:g} transitions/s per actor, {res['cores']} cores shared")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
