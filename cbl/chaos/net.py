"""`cbl chaos` cases with two hosts on one machine: the cut link and the killed router.

`TwoHosts` makes two network namespaces joined by a veth pair, with addresses only on
that pair (10.77.<n>.1 for the learner's host, .2 for the actors'), and removes them on
the way out, whatever happened. No traffic leaves the machine. The learner runs
`cbl learner --listen` in one namespace; `cbl actors` and `cbl status` run `--connect`
from the other (or, for the router case, everything connects to a `cbl router` in the
learner's namespace).

Both need root (`ip netns`); where they cannot run they say so in their row and do not
pass.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

from cbl.chaos.harness import METHOD, TASK, TrainRun, split_delivery_audit

LINK_DOWN_S = 20.0
ROUTER_DOWN_S = 10.0


class NeedsRoot(RuntimeError):
    pass


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


class TwoHosts:
    def __init__(self, tag: int = 0):
        n = 77 + tag
        self.learner_ns, self.actors_ns = f"cbl-l{os.getpid()}", f"cbl-a{os.getpid()}"
        self.veth_l, self.veth_a = f"cbl{os.getpid() % 100000}l", f"cbl{os.getpid() % 100000}a"
        self.learner_ip, self.actors_ip = f"10.{n}.0.1", f"10.{n}.0.2"

    def __enter__(self):
        if os.geteuid() != 0 or shutil.which("ip") is None:
            raise NeedsRoot("needs root and iproute2 (ip netns): run cbl chaos as root")
        try:
            for ns in (self.learner_ns, self.actors_ns):
                _ip("netns", "add", ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            _ip("link", "add", self.veth_l, "type", "veth", "peer", "name", self.veth_a)
            for dev, ns, addr in ((self.veth_l, self.learner_ns, self.learner_ip),
                                  (self.veth_a, self.actors_ns, self.actors_ip)):
                _ip("link", "set", dev, "netns", ns)
                _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
                _ip("-n", ns, "link", "set", dev, "up")
        except subprocess.CalledProcessError as e:
            self.__exit__()
            raise NeedsRoot(f"could not make the namespaces: {e.stderr.strip()}") from None
        return self

    def __exit__(self, *exc):
        for ns in (self.learner_ns, self.actors_ns):
            _ip("netns", "del", ns, check=False)  # takes the veth pair with it

    def on(self, ns: str) -> list:
        return ["ip", "netns", "exec", ns]

    def link(self, up: bool) -> None:
        _ip("-n", self.actors_ns, "link", "set", self.veth_a, "up" if up else "down")


def _status(hosts: TwoHosts, endpoint: str) -> dict:
    from cbl.chaos.harness import cbl_command

    p = subprocess.run(hosts.on(hosts.actors_ns) + cbl_command() + ["status", "--connect", endpoint, "--json"],
                       capture_output=True, text=True, timeout=60)
    try:
        return json.loads(p.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {"error": p.stderr.strip().splitlines()[-1:] or ["no answer"]}


def _status_until(hosts: TwoHosts, endpoint: str, live: int = 2, within: float = 40.0) -> tuple[dict, float]:
    """`cbl status` from the actors' host, again until it shows `live` actors or `within` s
    passed: after a fault each side reconnects on its own retry (Zenoh's: up to 4 s apart),
    and the liveliness tokens then travel again. Returns the last answer and the seconds."""
    t0 = time.monotonic()
    while True:
        st = _status(hosts, endpoint)
        if st.get("live_actors") == live or time.monotonic() - t0 > within:
            return st, round(time.monotonic() - t0, 1)
        time.sleep(1.0)


def _two_host_run(run_dir: Path, quick: bool, fault) -> dict:
    """The learner in one namespace, two actors in the other, `fault(hosts, ...)` in between."""
    seconds = 60 if quick else 110
    try:
        hosts = TwoHosts().__enter__()
    except NeedsRoot as e:
        return {"passed": False, "why": str(e)}
    procs = []
    try:
        listen = f"tcp/{hosts.learner_ip}:7447"
        router, connect, listen_l = None, listen, listen
        if fault is _router_fault:
            router = TrainRun(run_dir / "router", ["router", "--listen", listen], prefix=hosts.on(hosts.learner_ns))
            procs.append(router)
            time.sleep(2.0)
            listen_l = f"tcp/{hosts.learner_ip}:7448"
        learner = TrainRun(run_dir / "learner", ["learner", "--task", TASK, "--method", METHOD, "--budget-seconds",
                                                 str(seconds), "--run-dir", str(run_dir / "learner"), "--json"]
                           + ["--listen", listen_l] + (["--connect", connect] if router else []),
                           prefix=hosts.on(hosts.learner_ns))
        procs.append(learner)
        learner.wait_until(lambda: (run_dir / "learner" / "metrics.csv").exists(), 240, "the learner")
        actors = TrainRun(run_dir / "actors", ["actors", "--connect", connect, "--num", "2", "--out",
                                               str(run_dir / "actors"), "--seed", "0"], log_name="actors.log",
                          prefix=hosts.on(hosts.actors_ns))
        procs.append(actors)
        learner.wait_until(lambda: learner.episodes() > 0, 240, "the first episodes")
        before = _status(hosts, connect)
        faulted = fault(hosts, router, run_dir, listen)
        rc = learner.wait(seconds + 300)
        rc_actors = actors.wait(60)
    finally:
        for p in procs:
            p.kill()
        hosts.__exit__()
    audit = split_delivery_audit(run_dir)
    why = []
    if rc != 0 or rc_actors != 0:
        why.append(f"learner exited {rc}, actors {rc_actors}: {learner.tail(1)} {actors.tail(1)}")
    if before.get("live_actors") != 2:
        why.append(f"cbl status from the actors' host before the fault: {before}")
    if audit.get("lost") or audit.get("duplicated") or audit.get("rows_sent") != audit.get("replay_rows"):
        why.append(f"delivery: {audit}")
    if faulted.get("status_after") != 2:
        why.append(f"cbl status after the fault: {faulted.get('status_after')} live actors")
    if not audit.get("actors_recorded"):
        why.append("no actor wrote its delivery record")
    return {**faulted, **{k: audit[k] for k in ("lost", "duplicated", "rows_sent", "replay_rows", "resent", "error")
                          if k in audit}, "status_before": before.get("live_actors"),
            "passed": not why, "why": "; ".join(why)}


def _cut_fault(hosts: TwoHosts, router, run_dir: Path, endpoint: str) -> dict:
    time.sleep(5.0)
    hosts.link(False)
    time.sleep(LINK_DOWN_S)
    hosts.link(True)
    st, took = _status_until(hosts, endpoint)
    return {"link_down_s": LINK_DOWN_S, "status_after": st.get("live_actors"), "status_after_s": took}


def _router_fault(hosts: TwoHosts, router, run_dir: Path, endpoint: str) -> dict:
    time.sleep(5.0)
    router.kill()
    router.wait(10)
    time.sleep(ROUTER_DOWN_S)
    again = TrainRun(run_dir / "router2", ["router", "--listen", endpoint], prefix=hosts.on(hosts.learner_ns))
    router.proc = again.proc  # the case's cleanup kills the new one
    st, took = _status_until(hosts, endpoint)
    return {"router_down_s": ROUTER_DOWN_S, "status_after": st.get("live_actors"), "status_after_s": took}


def case_cut_link(run_dir: Path, quick: bool) -> dict:
    return _two_host_run(run_dir, quick, _cut_fault)


def case_router_kill(run_dir: Path, quick: bool) -> dict:
    return _two_host_run(run_dir, quick, _router_fault)
