"""`URSim`: the whole emulated controller, its servers and its real-time loop.

One thread steps `URController.step()` every servo period in wall-clock time
(time.monotonic; it sleeps until the next period's deadline, and a period that starts late
is an overrun, counted; after a stall of more than 10 periods it resynchronises instead of
racing to catch up). After each step it hands a state snapshot to the RTDE server, which
sends the output packages due at that period. Every port binds on `host` only, so tests run
emulators on 127.0.0.2, 127.0.0.3, ... side by side.
"""
from __future__ import annotations

import collections
import sys
import logging
import threading
import time

from .control_script import ControlScript, is_control_script
from .controller import URController
from .dashboard import DashboardServer
from .rtde_server import RTDEServer
from .script_server import ScriptServer

log = logging.getLogger("cbl.ursim")
PORTS = {"rtde": 30004, "dashboard": 29999, "script": 30003}


class URSim:
    """with URSim(plant, host="127.0.0.2", model="ur5") as sim: ... (every port on host)."""

    def __init__(self, plant, host: str = "127.0.0.1", model: str = "ur5", tcp_offset=None,
                 hand=None, ports: dict | None = None):
        self.host = host
        self.ports = dict(PORTS, **(ports or {}))
        self.controller = URController(plant, model=model, tcp_offset=tcp_offset, hand=hand)
        self.counters = collections.Counter()
        self.scripts: list = []  # the last programs received on the script port (text)
        self.overruns = 0
        self.periods = 0
        self.max_lateness = 0.0
        self.max_work, self.long_periods = 0.0, 0
        self._freeze_until = 0.0
        self._stop = threading.Event()
        self._servers = []
        try:
            self.rtde = RTDEServer(self.controller, host, self.ports["rtde"])
            self._servers.append(self.rtde)
            self.dashboard = DashboardServer(self, host, self.ports["dashboard"])
            self._servers.append(self.dashboard)
            self.script = ScriptServer(self, host, self.ports["script"])
            self._servers.append(self.script)
        except OSError:
            self.close()
            raise
        # The loop's wake-up needs the GIL, which a busy server thread holds for up to the
        # switch interval (5 ms by default, most of an 8 ms period): hand it over sooner.
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.0005))
        self._loop = threading.Thread(target=self._run, name="ursim-rt", daemon=True)
        self._loop.start()

    # ------------------------------------------------------------------ real-time loop
    def _run(self) -> None:
        from cbl_core.realtime import make_realtime

        self.realtime = make_realtime("ursim's real-time loop")
        c = self.controller
        dt = c.dt
        self._t0 = time.monotonic()
        deadline = self._t0 + dt
        while not self._stop.is_set():
            now = time.monotonic()
            if now < deadline:
                time.sleep(deadline - now)
            else:
                late = now - deadline
                self.max_lateness = max(self.max_lateness, late)
                if late > 0.2 * dt:  # started a fifth of a period late: an overrun
                    self.overruns += 1
                if late > 10 * dt:
                    deadline = now
            deadline += dt
            try:
                # The state as of the deadline (the last step's) goes out first, then the
                # period's step: a long step delays the next package by its excess only,
                # never this one by all of it (a UR's output keeps its period).
                t_work = time.monotonic()
                if t_work >= self._freeze_until:
                    snapshot = c.snapshot()
                    # A UR's timestamp is the time since its controller started, a clock: the
                    # controller's tick count falls behind it when this loop skips periods.
                    snapshot["timestamp"] = t_work - self._t0
                    self.rtde.publish(snapshot, c.tick)
                c.step()
                self.periods += 1
                work = time.monotonic() - t_work
                self.max_work = max(self.max_work, work)
                self.long_periods += work > dt  # outlasted its period: the next package came late
            except Exception:  # noqa: BLE001 - the loop must survive a bad plant step; logged
                log.exception("ursim real-time step failed")
                self.counters["step_errors"] += 1

    # ------------------------------------------------------------------ hooks of the servers
    def run_script(self, text: str) -> None:
        """A complete program arrived on the script port."""
        self.scripts = (self.scripts + [text])[-4:]
        c = self.controller
        if is_control_script(text):
            self.counters["control_scripts"] += 1
            log.info("ur-rtde control script received (%d lines): running its emulation", text.count("\n"))
            # a new program replaces the running one, as on the real controller
            c.start_program(ControlScript(text, c), lambda: ControlScript(text, c))
        else:
            self.counters["other_scripts"] += 1
            log.warning("script port: a program the emulator cannot run (%d chars), ignored: %r",
                        len(text), text[:80])

    def freeze_rtde(self, seconds: float) -> None:
        self._freeze_until = time.monotonic() + max(0.0, seconds)

    def stats(self) -> dict:
        c = self.controller
        with c.lock:
            prog = c.program
            return {
                "model": c.model.name, "frequency": c.model.frequency, "periods": self.periods,
                "realtime": getattr(self, "realtime", None),
                "overruns": self.overruns, "max_lateness_ms": round(1000 * self.max_lateness, 3),
                "max_work_ms": round(1000 * self.max_work, 3), "long_periods": self.long_periods,
                "max_tcp_step_mm": round(c.stats["max_tcp_step_mm"], 4),
                "servo_commands": c.stats["servo_commands"], "watchdog_expiries": c.stats["watchdog_expiries"],
                "protective_stops": c.stats["protective_stops"], "ik_failures": c.stats["ik_failures"],
                "runtime_state": c.runtime_state, "program_running": c.program_running,
                "safety_mode": c.safety_mode, "rtde_dropped_packages": self.rtde.dropped_packages(),
                "unknown_commands": dict(prog.unknown) if prog is not None else {},
                "unknown_commands_total": ControlScript.unknown_total,
                "rtde_frozen": time.monotonic() < self._freeze_until,
                **{k: v for k, v in self.counters.items()},
            }

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        self._stop.set()
        if getattr(self, "_loop", None) is not None:
            self._loop.join(timeout=0.5)
        for s in reversed(self._servers):
            s.close()
        self._servers = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
