"""What the bridge-on-ursim tests share (tests/ursim/test_bridge_on_ursim.py): fixtures that
start emulators and backends and stop them whatever happens, and helpers that stream
waypoints at the skill's period and resume the holds a loaded host causes, as the session
would. The host is shared and loses its CPU for seconds at a time (docs/results.md), so
the waits are polls with long limits; how fast things happen is `cbl bench robot`'s to say.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from bridge.rtde_backend import RTDEBackend
from ursim_proc import Sim, kill_tree, wait_for

PERIOD = 1 / 125.0
WAYPOINT = 0.05  # s, the skill's period
STEP_LIMIT_MM = 1000 * 0.25 * PERIOD  # speed 0.25 m/s times one servo period: 2 mm


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture
def sims():
    """Emulators made through `make(*args)`; every one killed at teardown whatever happens."""
    made = []

    def make(*args, **kw):
        s = Sim(*args, **kw)
        made.append(s)
        return s
    yield make
    for s in made:
        s.close()


@pytest.fixture
def backends():
    made = []

    def make(host, **kw):
        b = RTDEBackend(host, **kw)
        made.append(b)
        return b
    yield make
    for b in made:
        b.close()
        # ur-rtde's destructors disconnect again, sleeping 0.5 s each with the GIL held: let
        # them run here, not at a later garbage collection in the middle of another test's
        # servo loop (whose watchdog it would trip; see the report)
        b._control = b._receive = None


@pytest.fixture
def children():
    procs = []
    yield procs
    for p in procs:
        kill_tree(p)


def moving(backend, timeout=6.0) -> bool:
    """True once the backend accepts waypoints: a hold of the first cycles (stale output on
    a loaded host, or a program the watchdog ended) is resumed, as the bridge's monitor
    would on fresh markers."""
    time.sleep(0.3)
    end = time.monotonic() + timeout
    tries = 0
    while time.monotonic() < end:
        if backend.hold_reason() is None and not backend.held:
            return True
        if backend.fatal_reason() is not None:
            return False
        tries += 1
        if backend.resume():
            print(f"  (backend held after connect: {tries} resume() call(s) to move)")
            return True
        time.sleep(0.05)
    return False


def resumed(backend, sim, timeout=10.0, step=0.05):
    """(True, "") once `backend.resume()` succeeds within `timeout` s, else (False, what held
    it: the hold reasons seen, the emulator's timing, the CPU the host lost meanwhile). The
    limit is long because resume() is a poll and this host can lose its CPU for seconds
    (docs/results.md); an assertion on how fast it resumes belongs in `cbl bench robot`."""
    reasons, steal0 = set(), _steal()
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if backend.resume():
            return True, ""
        reasons.add(backend.hold_reason() or "(no reason)")
        time.sleep(step)
    if backend.resume():
        return True, ""
    emu = sim.stats()
    return False, (f"no resume in {timeout} s: held for {sorted(reasons)}, fatal {backend.fatal_reason()!r}; "
                   f"ursim overruns {emu['overruns']} of {emu['periods']} periods, runtime state "
                   f"{emu['runtime_state']}; host CPU stolen meanwhile {_steal() - steal0:.0%}")


def settles_at(backend, goal, timeout=5.0) -> bool:
    """The TCP comes within 1 mm of `goal`, the last waypoint streamed: a stale hold on the
    way is resumed and the waypoint sent again, as the session would."""
    def there():
        if backend.held and "stale" in (backend.hold_reason() or "stale") and backend.resume():
            backend.servo_to(goal)
        return np.linalg.norm(backend.tcp_pose()[:3] - np.asarray(goal)[:3]) < 1e-3
    return wait_for(there, timeout, step=0.05)


def _steal() -> float:
    """The fraction of this host's CPU time its hypervisor has taken since boot (/proc/stat)."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return v[7] / max(1, sum(v))
    except (OSError, IndexError, ValueError):
        return float("nan")


def line(start, direction, speed, n, dt=WAYPOINT):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    out = np.repeat(np.asarray(start, float)[None], n, 0)
    out[:, :3] += np.outer(np.arange(1, n + 1) * speed * dt, d)
    return out


def stream(backend, waypoints, dt=WAYPOINT, on_each=None, stale_ok=True, holds=None):
    """Each waypoint one skill period after the last; the number taken (servo_to True).
    Stops at a refusal, except one for stale controller output (this loaded host's
    scheduling stalls, > 2 periods): with `stale_ok` the backend is resumed, as the
    session does, and the hold's reason appended to `holds`."""
    t, taken = time.monotonic(), 0
    holds = [] if holds is None else holds
    for i, w in enumerate(waypoints):
        ok = backend.servo_to(w)
        if not ok:
            # None: the hold's cause has already cleared (the backend stays held until resume())
            reason = backend.hold_reason() or "cleared (stale output)"
            holds.append(reason)
            if not (stale_ok and "stale" in reason and wait_for(backend.resume, 3.0, step=0.01)):
                print(f"  stream refused at waypoint {i}: {reason!r}")
                break
            ok = backend.servo_to(w)
        taken += bool(ok)
        if on_each is not None:
            on_each(i)
        t += dt
        time.sleep(max(0.0, t - time.monotonic()))
    return taken


def connected(sims, backends, *args, **kw):
    """An emulator and a backend that moves. Up to 3 backends: on this loaded host the
    watchdog armed in connect() can end the program before the servo loop's first kick,
    which the backend then takes for a stop from outside (fatal; see the report)."""
    sim = sims(*args)
    for attempt in range(3):
        b = backends(sim.host, **kw)
        b.connect()
        if moving(b):
            return sim, b
        print(f"  (connect {attempt + 1}: backend not moving: {b.hold_reason()!r}, fatal {b.fatal_reason()!r})")
        b.close()
        b._control = b._receive = None  # the destructors' GIL-held sleeps now, not later
    raise AssertionError("no backend moved after 3 connects")
