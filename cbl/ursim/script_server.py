"""The script port (30003, the real controller's "real-time interface") of `cbl ursim`.

A client sends URScript text to it; the controller compiles and runs each complete
top-level program (`def name():` ... `end`, or a `sec` secondary program). The emulator
cannot run URScript. It recognises ur-rtde's control script (by its banner and its
register protocol) and runs `control_script.ControlScript`, a Python emulation of it, in
the controller's real-time loop; any other program is logged and counted, and changes
nothing. The real port also streams a 1 kB state package every period to each client;
ur-rtde never reads it, so the emulator sends nothing back (see docs/ursim.md).
"""
from __future__ import annotations

import logging
import re
import socket
import threading

from .tcp_server import LoopbackServer

log = logging.getLogger("cbl.ursim.script")
_TOP = re.compile(r"^(def|sec)\s+(\w+)\s*\(\s*\)\s*:")


def complete_programs(buffer: str):
    """(programs, rest): the complete top-level programs at the start of `buffer`."""
    programs, lines, start, inside = [], buffer.split("\n"), 0, False
    consumed = 0
    for i, line in enumerate(lines[:-1]):  # the last piece has no newline yet
        raw = line.rstrip("\r")
        if not inside and _TOP.match(raw):
            inside, start = True, i
        elif inside and raw == "end":
            programs.append("\n".join(lines[start:i + 1]) + "\n")
            inside, consumed = False, i + 1
        elif not inside and raw.strip() == "":
            consumed = i + 1
        elif not inside:
            # a one-line statement outside a program (the real controller runs it as one)
            programs.append(raw + "\n")
            consumed = i + 1
    return programs, "\n".join(lines[consumed:])


class ScriptServer(LoopbackServer):
    name = "ursim-script"

    def __init__(self, sim, host: str, port: int = 30003):
        self.sim = sim
        super().__init__(host, port)

    def _serve(self, sock, addr) -> None:
        buf = ""
        try:
            while not self.stop_event.is_set():
                try:
                    chunk = sock.recv(65536)
                except socket.timeout:
                    continue
                if not chunk:
                    break
                buf += chunk.decode("utf-8", errors="replace")
                programs, buf = complete_programs(buf)
                for p in programs:
                    self.sim.run_script(p)
        except OSError:
            pass
        finally:
            sock.close()
