"""The dashboard server (port 29999) of `cbl ursim`: UR's line protocol, one command per line.

It greets with the real one's banner and answers what ur-rtde's DashboardClient and
RTDEControlInterface ask (PolyscopeVersion, get serial number, is in remote control,
robotmode, safetymode, safetystatus, programState, running, ...) and the commands that
change state (play, pause, stop, unlock protective stop, close safety popup, power on/off,
brake release). Unknown commands answer `could not understand: '...'`, as the real one.

Emulator-only extensions start with `ursim ` (a real controller has none of these; they
inject faults and drive the plant's scene, answering JSON where they return data):
  ursim protective-stop          a protective stop, as an arm contact makes
  ursim safeguard-stop on|off    a safeguard stop (pauses the program; off resumes it)
  ursim estop on|off             a robot emergency stop (program ends, arm powers off)
  ursim freeze-rtde SECONDS      no RTDE output packages for that long (connections kept)
  ursim drop-program             the running program ends, as if the controller killed it
  ursim reset SEED               plant.reset_scene(SEED), the targets resynced: the IC as JSON
  ursim scene                    plant.scene_status() as JSON
  ursim stats                    JSON: periods, overruns, the largest TCP step of one period
                                 (mm), servo commands, watchdog expiries, program state, ...
"""
from __future__ import annotations

import json
import logging
import socket
import threading

from . import controller as C
from .tcp_server import LoopbackServer

log = logging.getLogger("cbl.ursim.dashboard")
GREETING = "Connected: Universal Robots Dashboard Server"
PROGRAM = "rtde_control"  # the name the control script's program runs under
_RUNTIME = {C.STOPPING: "STOPPED", C.STOPPED: "STOPPED", C.PLAYING: "PLAYING", C.PAUSING: "PAUSED",
            C.PAUSED: "PAUSED", C.RESUMING: "PLAYING"}
_ROBOT = {3: "POWER_OFF", 5: "IDLE", 7: "RUNNING"}
_SAFETY = {1: "NORMAL", 3: "PROTECTIVE_STOP", 5: "SAFEGUARD_STOP", 7: "ROBOT_EMERGENCY_STOP", 9: "FAULT"}


def _json(x) -> str:
    return json.dumps(x, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o), sort_keys=True)


class DashboardServer(LoopbackServer):
    name = "ursim-dashboard"

    def __init__(self, sim, host: str, port: int = 29999):
        self.sim, self.c = sim, sim.controller
        super().__init__(host, port)

    def _serve(self, sock, addr) -> None:
        buf = b""
        try:
            sock.sendall((GREETING + "\n").encode())
            while not self.stop_event.is_set():
                try:
                    chunk = sock.recv(4096)
                except socket.timeout:
                    continue
                if not chunk:
                    break
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    text = line.decode(errors="replace").strip()
                    reply = self.answer(text)
                    sock.sendall((reply + "\n").encode())
                    if text == "quit":
                        return
        except OSError:
            pass
        finally:
            sock.close()

    def answer(self, cmd: str) -> str:
        """The reply to one dashboard command (without its newline)."""
        c, low = self.c, cmd.lower()
        with c.lock:
            if cmd.startswith("ursim "):
                return self._extension(cmd[6:].split())
            if low == "polyscopeversion":
                return c.model.polyscope
            if low == "version":
                return "Version: " + ".".join(map(str, c.model.version))
            if low == "get serial number":
                return c.model.serial
            if low == "get robot model":
                return c.model.name.upper()
            if low == "is in remote control":
                return "true"
            if low == "robotmode":
                return "Robotmode: " + _ROBOT.get(c.robot_mode, str(c.robot_mode))
            if low == "safetymode":
                return "Safetymode: " + _SAFETY.get(c.safety_mode, str(c.safety_mode))
            if low == "safetystatus":
                return "Safetystatus: " + _SAFETY.get(c.safety_mode, str(c.safety_mode))
            if low == "programstate":
                return f"{_RUNTIME[c.runtime_state]} {PROGRAM}"
            if low == "running":
                return "Program running: " + ("true" if c.program_running else "false")
            if low == "get loaded program":
                return f"Loaded program: {PROGRAM}" if c.program_source else "No program loaded"
            if low == "isprogramsaved":
                return f"true {PROGRAM}"
            if low == "play":
                return "Starting program" if c.play() else "Failed to execute: play"
            if low == "pause":
                return "Pausing program" if c.pause("dashboard") else "Failed to execute: pause"
            if low == "stop":
                # "Stopped" also when the program has already ended: ur-rtde's constructor and
                # reuploadScript send stopScript and then this, and throw on anything else.
                if c.runtime_state != C.STOPPED:
                    c.stop_program("dashboard stop")
                return "Stopped"
            if low == "unlock protective stop":
                return "Protective stop releasing" if c.unlock_protective_stop() else \
                    "Cannot unlock protective stop until 5s after occurrence. Always inspect cause of protective stop before unlocking"
            if low == "close safety popup":
                return "closing safety popup"
            if low == "close popup":
                return "closing popup"
            if low == "power on":
                return "Powering on" if c.power(True) else "Failed to execute: power on"
            if low == "power off":
                c.power(False)
                return "Powering off"
            if low == "brake release":
                return "Brake releasing" if c.brake_release() else "Failed to execute: brake release"
            if low == "restart safety":
                return "Restarting safety"
            if low == "quit":
                return "Disconnected"
            if low.startswith("popup ") or low.startswith("addtolog "):
                return "showing popup" if low.startswith("popup") else "Added log message"
            if low.startswith("setuserrole") or low.startswith("load "):
                return "Failed to execute: " + cmd  # the emulator has no programs on disk
        self.sim.counters["dashboard_unknown"] += 1
        return f"could not understand: '{cmd}'"

    def _extension(self, args: list) -> str:
        c, sim = self.c, self.sim
        try:
            what = args[0] if args else ""
            if what == "protective-stop":
                c.protective_stop()
                return "protective stop"
            if what in ("safeguard-stop", "estop") and len(args) == 2 and args[1] in ("on", "off"):
                (c.safeguard_stop if what == "safeguard-stop" else c.emergency_stop)(args[1] == "on")
                return f"{what} {args[1]}"
            if what == "freeze-rtde" and len(args) == 2:
                seconds = float(args[1])
                sim.freeze_rtde(seconds)
                return f"rtde frozen for {seconds:g} s"
            if what == "drop-program":
                c.stop_program("dropped (ursim drop-program)")
                return "program dropped"
            if what == "reset" and len(args) == 2:
                return _json({"ic": c.reset_scene(int(args[1]))})
            if what == "scene":
                return _json(c.plant.scene_status())
            if what == "stats":
                return _json(sim.stats())
        except (ValueError, NotImplementedError) as e:
            return _json({"error": f"{type(e).__name__}: {e}"})
        return f"could not understand: 'ursim {' '.join(args)}'"
