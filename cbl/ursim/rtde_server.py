"""RTDE (port 30004) of `cbl ursim`: UR's Real-Time Data Exchange binary protocol.

Every message is a 3-byte header (uint16 size including the header, uint8 type; all
big-endian) and a payload. The server answers protocol version 2 requests ('V'), the
controller version ('v'), output and input recipe setups ('O', 'I'), start and pause
('S', 'P') and takes input data packages ('U'); text messages ('M') are logged. Each
client connection has its own recipes, numbered from 1 in the order set up (ur-rtde's
control interface relies on that numbering for its input recipes), and an input variable
another connection has claimed is IN_USE, as on the real controller.

Output packages are made by the real-time loop (cbl.ursim.server): once per controller
period it hands a snapshot to `publish`, which packs it for every started recipe whose
frequency divides that period and sends it from the loop itself (a hand-over to a sender
thread cost a wake-up and the GIL, and delivered 0.6% of packages over two periods late).
A client whose socket buffer stays full for the send timeout is dropped and counted.
"""
from __future__ import annotations

import logging
import socket
import struct
import threading

from . import rtde_fields as F
from .tcp_server import LoopbackServer

log = logging.getLogger("cbl.ursim.rtde")
HEADER = struct.Struct(">HB")
PROTOCOL_VERSION = 2


def recv_exact(sock: socket.socket, n: int, stop: threading.Event) -> bytes:
    """n bytes, or b'' on EOF or stop. The socket has a short timeout so close() is quick."""
    buf = bytearray()
    while len(buf) < n:
        if stop.is_set():
            return b""
        try:
            chunk = sock.recv(n - len(buf))
        except socket.timeout:
            continue
        except OSError:
            return b""
        if not chunk:
            return b""
        buf += chunk
    return bytes(buf)


class _Recipe:
    def __init__(self, rid, names, types, frequency=0.0):
        self.id, self.names, self.types, self.frequency = rid, names, types, frequency
        self.struct = F.struct_for(types)


class _Connection:
    def __init__(self, server, sock, addr):
        self.server, self.sock, self.addr = server, sock, addr
        self.outputs: list[_Recipe] = []
        self.inputs: list[_Recipe] = []
        self.started = False
        self.dropped = 0
        self.send_lock = threading.Lock()

    def send(self, mtype: bytes, payload: bytes = b"") -> None:
        with self.send_lock:
            self.sock.sendall(HEADER.pack(HEADER.size + len(payload), mtype[0]) + payload)

    # ------------------------------------------------------------------ the reader thread
    def serve(self) -> None:
        stop = self.server.stop_event
        try:
            while not stop.is_set():
                head = recv_exact(self.sock, HEADER.size, stop)
                if not head:
                    break
                size, mtype = HEADER.unpack(head)
                body = recv_exact(self.sock, size - HEADER.size, stop) if size > HEADER.size else b""
                if size > HEADER.size and not body:
                    break
                self.handle(chr(mtype), body)
        except (OSError, struct.error, ValueError) as e:
            log.info("RTDE client %s: %s", self.addr, e)
        finally:
            self.server.drop(self)

    def handle(self, t: str, body: bytes) -> None:
        log.debug("RTDE %s <- %r %r", self.addr, t, body[:200])
        c = self.server.controller
        if t == "V":
            (version,) = struct.unpack(">H", body[:2])
            self.send(b"V", struct.pack(">B", int(version == PROTOCOL_VERSION)))
        elif t == "v":
            self.send(b"v", struct.pack(">IIII", *c.model.version))
        elif t == "M":
            log.info("RTDE text message from %s: %r", self.addr, body)
        elif t == "O":
            (freq,) = struct.unpack(">d", body[:8])
            names = [n for n in body[8:].decode().split(",") if n]
            self.send(b"O", self.setup_outputs(freq, names))
        elif t == "I":
            names = [n for n in body.decode().split(",") if n]
            self.send(b"I", self.server.setup_inputs(self, names))
        elif t == "S":
            self.started = bool(self.outputs) or bool(self.inputs)
            self.send(b"S", struct.pack(">B", int(self.started)))
        elif t == "P":
            self.started = False
            self.send(b"P", struct.pack(">B", 1))
        elif t == "U":
            rid = body[0]
            if not 1 <= rid <= len(self.inputs):
                log.warning("RTDE data package for unknown input recipe %d from %s", rid, self.addr)
                return
            r = self.inputs[rid - 1]
            values = F.unflatten(r.struct.unpack(body[1:1 + r.struct.size]), r.types)
            c.write_inputs(dict(zip(r.names, values)))
        else:
            log.warning("RTDE: unknown message type %r from %s", t, self.addr)

    def setup_outputs(self, freq: float, names: list) -> bytes:
        types = [F.output_type(n) or "NOT_FOUND" for n in names]
        ok = names and "NOT_FOUND" not in types and 0 < freq <= self.server.controller.model.frequency
        rid = 0
        if ok:
            rid = len(self.outputs) + 1
            self.outputs.append(_Recipe(rid, names, types, freq))
        elif freq > self.server.controller.model.frequency:
            log.warning("RTDE output recipe at %g Hz above the controller's %g Hz", freq,
                        self.server.controller.model.frequency)
        return struct.pack(">B", rid) + ",".join(types).encode()

    # ------------------------------------------------------------------ output packages
    def offer(self, snapshot: dict, tick: int, ctrl_freq: float) -> None:
        if not self.started:
            return
        for r in self.outputs:
            every = max(1, round(ctrl_freq / r.frequency))
            if tick % every:
                continue
            values = [_value(snapshot, n, t) for n, t in zip(r.names, r.types)]
            payload = struct.pack(">B", r.id) + r.struct.pack(*F.flatten(values, r.types))
            # The socket's buffer holds seconds of packages: only a client gone quiet fills it.
            try:
                self.send(b"U", payload)
            except OSError:  # a timeout (a partial package: the stream is lost) or a closed socket
                self.dropped += 1
                self.server.drop(self)
                return


def _value(snapshot: dict, name: str, rtde_type: str):
    reg = F.register(name)
    if reg:
        io, kind, idx = reg
        if kind == "bit":
            return bool(snapshot[f"{io}_bits"] >> idx & 1)
        return snapshot[f"{io}_{kind}"][idx]
    v = snapshot.get(name)
    if v is None:
        return F.zero(rtde_type)
    if rtde_type.startswith("VECTOR"):
        return tuple(float(x) if "D" in rtde_type else int(x) for x in v)
    return v


class RTDEServer(LoopbackServer):
    """Accepts RTDE clients on (host, port); `publish` is called by the real-time loop."""

    name = "ursim-rtde"

    def __init__(self, controller, host: str, port: int = 30004):
        self.controller = controller
        self.connections: list[_Connection] = []
        self.claimed: dict = {}  # input variable -> the connection that set it up
        self.lock = threading.Lock()
        self._conn_of: dict = {}
        super().__init__(host, port)

    def _accepted(self, sock, addr) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # Seconds of packages: a client that falls behind for a moment (its process starved)
        # is not dropped; one that stops reading fills it, and is.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
        conn = _Connection(self, sock, addr)
        with self.lock:
            self.connections.append(conn)
            self._conn_of[sock] = conn

    def _serve(self, sock, addr) -> None:
        with self.lock:
            conn = self._conn_of.pop(sock)
        conn.serve()

    def setup_inputs(self, conn: _Connection, names: list) -> bytes:
        with self.lock:
            types = []
            for n in names:
                t = F.input_type(n)
                owner = self.claimed.get(n)
                types.append("NOT_FOUND" if t is None else "IN_USE" if owner not in (None, conn) else t)
            rid = 0
            if names and not {"NOT_FOUND", "IN_USE"} & set(types):
                rid = len(conn.inputs) + 1
                conn.inputs.append(_Recipe(rid, names, types))
                for n in names:
                    self.claimed[n] = conn
        return struct.pack(">B", rid) + ",".join(types).encode()

    def drop(self, conn: _Connection) -> None:
        with self.lock:
            if conn in self.connections:
                self.connections.remove(conn)
            for n in [n for n, c in self.claimed.items() if c is conn]:
                del self.claimed[n]
        try:
            conn.sock.close()
        except OSError:
            pass

    def publish(self, snapshot: dict, tick: int) -> None:
        with self.lock:
            conns = list(self.connections)
        for conn in conns:
            conn.offer(snapshot, tick, self.controller.model.frequency)

    def dropped_packages(self) -> int:
        with self.lock:
            return sum(c.dropped for c in self.connections)

    def close(self) -> None:
        with self.lock:
            conns = list(self.connections)
        super().close()
        for c in conns:
            self.drop(c)


SEND_BUFFER = 1 << 22  # bytes per client connection (the kernel may cap it at net.core.wmem_max)
