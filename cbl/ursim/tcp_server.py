"""The emulator's TCP servers' common part: listen on one loopback address, accept clients,
serve each in a thread of its own at the real-time loop's priority, close within a second.

Every thread of the emulator that takes the GIL runs at that priority (cbl_core.realtime):
a normal one preempted by another process while it holds the GIL would stall the loop.
"""
from __future__ import annotations

import socket
import threading

POLL_S = 0.1  # s: how often a blocked accept or recv looks at the stop flag


def listen(host: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    # SO_REUSEADDR: a restarted emulator (or the next test) binds at once despite TIME_WAIT
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(8)
    sock.settimeout(POLL_S)
    return sock


class LoopbackServer:
    """Subclasses serve one client in `_serve(sock, addr)` (from its own thread); `_accepted`
    may set the client's socket up first."""

    name = "ursim"

    def __init__(self, host: str, port: int):
        self.stop_event = threading.Event()
        self.sock = listen(host, port)
        self.clients: list = []
        self.threads = [threading.Thread(target=self._accept, name=f"{self.name}-accept", daemon=True)]
        self.threads[0].start()

    def _accepted(self, sock, addr) -> None:
        pass

    def _serve(self, sock, addr) -> None:
        raise NotImplementedError

    def _run_client(self, sock, addr) -> None:
        from cbl_core.realtime import make_realtime

        make_realtime(f"{self.name}'s client thread")
        self._serve(sock, addr)

    def _accept(self) -> None:
        while not self.stop_event.is_set():
            try:
                sock, addr = self.sock.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            sock.settimeout(POLL_S)
            self.clients.append(sock)
            self._accepted(sock, addr)
            th = threading.Thread(target=self._run_client, args=(sock, addr), name=f"{self.name}-{addr[1]}",
                                  daemon=True)
            th.start()
            self.threads.append(th)

    def close(self) -> None:
        self.stop_event.set()
        try:
            self.sock.close()
        except OSError:
            pass
        for s in list(self.clients):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for th in self.threads:
            th.join(timeout=0.5)
