"""`cbl chaos`: the fault-injection suite, with real processes and real Zenoh on loopback.

Each case starts what it needs (`cbl train`, or `cbl learner` and `cbl actors` in two
network namespaces), injects its fault, lets the run finish by its own budget, and
checks what it left (cbl/chaos/harness.py's delivery audit). Every case is bounded in time
and stops by itself; `quick` runs a shorter version of the same case (the tests).

| case | fault | passes when |
|---|---|---|
| actor-kill | SIGKILL a random actor, 10 times | the learner runs on (no restart), every kill is restarted, the replay holds no non-finite or doubled row |
| learner-kill | SIGKILL the learner 40 s in | `cbl train` restarts it from its checkpoint, 0 transitions lost, 0 doubled |
| learner-stop | SIGSTOP the learner 20 s, then SIGCONT | 0 lost, 0 doubled, no restart needed |
| learner-resume | `cbl learner` SIGKILLed after its first checkpoint, `cbl learner --resume` by hand 15 s later, `cbl actors` live throughout | the same actors deliver their spools to it: 0 lost, 0 doubled, no actor restarted |
| cut-link | the veth between learner and actors hosts down 20 s | both reconnect, 0 lost, 0 doubled |
| router-kill | the router between them killed, restarted after 10 s | the same |
| fuzz | 10,000 fuzzed messages on every key | every one accounted for, replay untouched, all still work |
| flood | through the secured router, actor2's certificate sends its own keys at 10x an actor's rate for 30 s | the learner's update rate within 20% of a calm run's, the excess over its per-identity limit dropped, the other actors lose nothing |
| corrupt-files | truncated and garbage checkpoint, demonstrations, roadmap, config | a one-line error, the good file untouched |
"""
from __future__ import annotations

import json
import random
import signal
import time
from pathlib import Path

from cbl_core.errors import CBLError

from cbl.chaos.harness import TrainRun, delivery_audit_or_error, signal_pid


def _endpoint() -> str:
    from cbl_core.zenoh_session import free_local_endpoint

    return free_local_endpoint()


def _delivery_checks(run: TrainRun, rc: int, audit: dict, restarts: int) -> tuple[bool, str]:
    summary = _summary(run)
    why = []
    if rc != 0:
        why.append(f"cbl train exited {rc}: {run.tail(2)}")
    if summary.get("learner_restarts") != restarts:
        why.append(f"{summary.get('learner_restarts')} learner restarts, expected {restarts}")
    if audit.get("lost") or audit.get("duplicated") or audit.get("rows_sent") != audit.get("replay_rows"):
        why.append(f"lost {audit.get('lost')}, duplicated {audit.get('duplicated')}, rows sent "
                   f"{audit.get('rows_sent')} against {audit.get('replay_rows')} stored")
    if audit.get("actors_recorded", 0) < 1:
        why.append("no actor wrote its delivery record")
    return not why, "; ".join(why)


def _delivery_result(run: TrainRun, rc: int, restarts: int, landed: bool, fault: str) -> tuple:
    """(audit, passed, why) of a case whose fault on the learner must lose and double nothing."""
    audit = delivery_audit_or_error(run.run_dir)
    ok, why = _delivery_checks(run, rc, audit, restarts)
    if not landed:
        ok, why = False, f"the learner was not found to {fault}"
    return audit, ok, why


def _summary(run: TrainRun) -> dict:
    try:
        return json.loads(run.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        try:
            return json.loads((run.run_dir / "summary.json").read_text())
        except (OSError, ValueError):
            return {}


# ----------------------------------------------------------------------------- cases
def case_actor_kill(run_dir: Path, quick: bool) -> dict:
    kills, seconds = (2, 45) if quick else (10, 150)
    run = TrainRun.train(run_dir, seconds, _endpoint())
    rng = random.Random(0)
    done, learner0 = 0, None
    try:
        run.wait_until(lambda: run.episodes() > 0, 240, "the first episodes")
        learner0 = run.learner_pid()
        first_seen: dict = {}
        while done < kills and run.running():
            now = time.monotonic()
            pids = run.actor_pids()
            for a in pids:
                first_seen.setdefault(a, now)
            ripe = [a for a in pids if now - first_seen[a] > 4.0]  # each incarnation lives a little
            if ripe:
                victim = rng.choice(ripe)
                if signal_pid(pids[victim], signal.SIGKILL):
                    done += 1
                first_seen[victim] = float("inf")  # this one is dead; its replacement has a new id
            time.sleep(1.0)
    finally:
        rc = run.wait(seconds + 180)
    summary, audit = _summary(run), delivery_audit_or_error(run_dir)
    why = []
    if rc != 0:
        why.append(f"cbl train exited {rc}: {run.tail(2)}")
    if done < kills:
        why.append(f"only {done} of {kills} kills landed")
    if summary.get("learner_restarts") != 0 or run.learner_pid() != learner0:
        why.append("the learner stopped")
    if (summary.get("actor_restarts") or 0) < done:
        why.append(f"{summary.get('actor_restarts')} actor restarts for {done} kills")
    if audit.get("duplicated") or not audit.get("replay_finite"):
        why.append(f"replay: {audit}")
    return {"kills": done, "actor_restarts": summary.get("actor_restarts"), "learner_restarts":
            summary.get("learner_restarts"), **_figures(audit), "passed": not why, "why": "; ".join(why)}


def case_learner_kill(run_dir: Path, quick: bool) -> dict:
    # 40 s in: after the first checkpoint (every 30 s); the quick version kills it before, so
    # its learner starts again from scratch and the spools deliver everything from seq 0.
    # The restarted learner needs a budget well past the actors' reconnection: with 20 s one
    # run ended just as the actors found it, having stored nothing (a clean-clone CI run).
    at, seconds = (20, 45) if quick else (40, 90)
    run = TrainRun.train(run_dir, seconds, _endpoint())
    try:
        run.wait_until(lambda: run.episodes() > 0, 240, "the first episodes")
        t0 = time.monotonic()
        run.wait_until(lambda: time.monotonic() - t0 > at - 5, at + 30, f"{at} s of training")
        killed = signal_pid(run.learner_pid(), signal.SIGKILL)
    finally:
        rc = run.wait(seconds + 240)
    audit, ok, why = _delivery_result(run, rc, restarts=1, landed=killed, fault="kill")
    summary = _summary(run)  # the restarted learner's: how long the actors took to reach it
    return {"killed_at_s": at, "learner_restarts": summary.get("learner_restarts"),
            "reconnect_s": summary.get("first_transitions_s"), **_figures(audit), "passed": ok, "why": why}


def case_learner_stop(run_dir: Path, quick: bool) -> dict:
    pause, seconds = (12, 45) if quick else (20, 90)
    run = TrainRun.train(run_dir, seconds, _endpoint())
    try:
        run.wait_until(lambda: run.episodes() > 0, 240, "the first episodes")
        time.sleep(5)
        pid = run.learner_pid()
        stopped = signal_pid(pid, signal.SIGSTOP)
        time.sleep(pause)
        signal_pid(pid, signal.SIGCONT)
    finally:
        rc = run.wait(seconds + 240)
    audit, ok, why = _delivery_result(run, rc, restarts=0, landed=stopped, fault="stop")
    return {"paused_s": pause, **_figures(audit), "passed": ok, "why": why}


def case_learner_resume(run_dir: Path, quick: bool) -> dict:
    """A learner host's own recovery: no `cbl train` to restart it, the operator does."""
    from cbl.chaos.harness import METHOD, TASK, split_delivery_audit

    after_ckpt, down, seconds = (2, 5, 40) if quick else (10, 15, 60)
    endpoint, ldir = _endpoint(), run_dir / "learner"
    common = ["--listen", endpoint, "--eval-episodes", "0", "--json"]
    learner = TrainRun(ldir, ["learner", "--task", TASK, "--method", METHOD, "--run-dir", str(ldir),
                              "--budget-seconds", "600"] + common, log_name="learner.log")
    actors = TrainRun(run_dir / "actors", ["actors", "--connect", endpoint, "--num", "2", "--seed", "0",
                                           "--out", str(run_dir / "actors"), "--wait", "240", "--json"],
                      log_name="actors.log")
    resumed, rc, rc_actors, killed = None, None, None, False
    try:
        learner.wait_until(lambda: (ldir / "policy.pt").exists() and learner.episodes() > 0, 300,
                           "the first checkpoint")
        time.sleep(after_ckpt)
        learner.kill()  # SIGKILL: its process group is the learner alone
        killed = learner.wait(10) == -signal.SIGKILL
        time.sleep(down)  # the actors act on into their spools
        resumed = TrainRun(ldir, ["learner", "--resume", str(ldir), "--budget-seconds", str(seconds)] + common,
                           log_name="learner-resumed.log")
        rc = resumed.wait(seconds + 240)
        rc_actors = actors.wait(60)
    finally:
        for p in (learner, actors, resumed):
            if p is not None:
                p.kill()
    audit = split_delivery_audit(run_dir)
    summary = _summary(resumed) if resumed is not None else {}
    why = []
    if not killed:
        why.append(f"the first learner was not killed: {learner.tail(1)}")
    if rc != 0 or rc_actors != 0:
        why.append(f"resumed learner exited {rc}, actors {rc_actors}: {resumed and resumed.tail(1)} {actors.tail(1)}")
    if summary.get("actor_restarts"):
        why.append(f"{summary.get('actor_restarts')} actor restarts: the spools went with them")
    if audit.get("lost") or audit.get("duplicated") or audit.get("rows_sent") != audit.get("replay_rows"):
        why.append(f"delivery: {audit}")
    if not audit.get("actors_recorded"):
        why.append("no actor wrote its delivery record")
    return {"down_s": down, "actor_restarts": summary.get("actor_restarts"),
            "reconnect_s": summary.get("first_transitions_s"), **_figures(audit), "passed": not why,
            "why": "; ".join(why)}


def case_fuzz(run_dir: Path, quick: bool) -> dict:
    from cbl.chaos.fuzz import case_fuzz as fuzz

    res = fuzz(run_dir, n=300 if quick else 10_000, progress=False)
    bad = [r["key"] for r in res["keys"] if not r["passed"]]
    return {"messages": res["messages"], "accounted": res["accounted"], "keys": len(res["keys"]),
            "passed": res["passed"], "why": f"failed keys: {', '.join(bad)}" if bad else "",
            "per_key": res["keys"]}


def _figures(audit: dict) -> dict:
    keys = ("lost", "duplicated", "rows_sent", "replay_rows", "resent", "spool_dropped", "error")
    return {k: audit[k] for k in keys if k in audit}


def case_cut_link(run_dir: Path, quick: bool) -> dict:
    from cbl.chaos.net import case_cut_link as cut

    return cut(run_dir, quick)


def case_router_kill(run_dir: Path, quick: bool) -> dict:
    from cbl.chaos.net import case_router_kill as router

    return router(run_dir, quick)


def case_flood(run_dir: Path, quick: bool) -> dict:
    from cbl.chaos.flood import case_flood as flood

    return flood(run_dir, quick)


def case_corrupt_files(run_dir: Path, quick: bool) -> dict:
    from cbl.chaos.files import case_corrupt_files as corrupt

    return corrupt(run_dir, quick)


CASES = {"actor-kill": case_actor_kill, "learner-kill": case_learner_kill, "learner-stop": case_learner_stop,
         "learner-resume": case_learner_resume, "cut-link": case_cut_link, "router-kill": case_router_kill, "fuzz": case_fuzz,
         "flood": case_flood, "corrupt-files": case_corrupt_files}


def run_chaos(run_dir, case: str | None = None, quick: bool = False, progress: bool = True) -> list:
    """Run one case or all; every row {"case", "passed", "seconds", "why", figures...}."""
    if case is not None and case not in CASES:
        raise CBLError(f"unknown case {case!r}; the cases: {', '.join(CASES)}")
    run_dir = Path(run_dir)
    rows = []
    for name in [case] if case else list(CASES):
        if progress:
            print(f"chaos: {name} ...", flush=True)
        d = run_dir / name
        if d.exists():
            import shutil

            shutil.rmtree(d)
        d.mkdir(parents=True)
        t0 = time.monotonic()
        try:
            row = CASES[name](d, quick)
        except Exception as e:  # noqa: BLE001 - one case failing does not stop the suite
            row = {"passed": False, "why": f"{e.__class__.__name__}: {e}"}
        rows.append({"case": name, "passed": row.pop("passed"), "seconds": round(time.monotonic() - t0, 1), **row})
        if progress:
            r = rows[-1]
            print(f"chaos: {name} {'passed' if r['passed'] else 'FAILED'} in {r['seconds']:.0f} s"
                  + (f": {r['why']}" if r.get("why") else ""), flush=True)
    return rows
