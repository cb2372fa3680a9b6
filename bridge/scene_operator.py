"""Who puts the scene back between the bridge's episodes on a robot, and who can say how an
episode ended.

On a real cell that is a person: the bridge asks them to set the scene up and waits for
Enter, and success is not known to it (`PersonAtTheCell`). Against `cbl ursim` the
emulator's own scene does both, through its dashboard's emulator-only commands
(`UrsimScene`: `unlock protective stop`, then `ursim reset SEED` puts the task's IC of
that seed with the twin's discrepancies and the arm at its start joints; `ursim scene`
reads success and collision).
"""
from __future__ import annotations

import json
import socket

from cbl_core.errors import CBLError

DASHBOARD_PORT = 29999
TIMEOUT = 5.0  # s for one dashboard answer (a scene reset rebuilds the IC: well under this)


class PersonAtTheCell:
    def __init__(self, episodes: int, prompt=input):
        self.episodes, self.prompt, self._n = episodes, prompt, 0

    def reset(self, ic_seed) -> dict:
        self._n += 1
        self.prompt(f"episode {self._n}/{self.episodes}: set the scene up, then press Enter ")
        return {}

    def status(self) -> dict:
        return {}

    def close(self) -> None:
        pass


class UrsimScene:
    """`cbl ursim`'s scene at `host`, over one dashboard connection."""

    def __init__(self, host: str, port: int = DASHBOARD_PORT):
        self.host, self.port = host, port
        try:
            self._sock = socket.create_connection((host, port), timeout=TIMEOUT)
        except OSError as e:
            raise CBLError(f"cannot reach cbl ursim's dashboard at {host}:{port}: {e}") from None
        self._file = self._sock.makefile("rwb")
        self._file.readline()  # the greeting

    def _ask(self, command: str):
        try:
            self._file.write((command + "\n").encode())
            self._file.flush()
            line = self._file.readline().decode(errors="replace").strip()
        except OSError as e:
            raise CBLError(f"cbl ursim's dashboard went away: {e}") from None
        try:
            return json.loads(line)
        except ValueError:
            raise CBLError(f"cbl ursim answered {command!r} with {line[:120]!r}, not JSON: "
                           "is this a real robot's dashboard? (--camera ursim is for cbl ursim)") from None

    def reset(self, ic_seed) -> dict:
        # As the person putting a cell back does: a protective stop of the last episode is
        # unlocked on the pendant first (the robot's program is then uploaded again).
        self._file.write(b"unlock protective stop\n")
        self._file.flush()
        self._file.readline()
        answer = self._ask(f"ursim reset {int(ic_seed)}")
        if isinstance(answer, dict) and answer.get("error"):
            raise CBLError(f"cbl ursim could not reset its scene: {answer['error']}")
        return answer

    def status(self) -> dict:
        answer = self._ask("ursim scene")
        return answer if isinstance(answer, dict) else {}

    def close(self) -> None:
        for f in (self._file, self._sock):
            try:
                f.close()
            except OSError:
                pass
