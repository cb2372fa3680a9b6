"""The wire protocol between actors, learner, bridge and tools: versioned msgpack messages.

Every message is a msgpack map with at least `v` (PROTOCOL_VERSION), `kind` and
`sender`. numpy arrays travel as maps {"dtype": "<f4", "shape": [...], "data": bytes}: raw
little-endian bytes, no pickle. docs/wire-protocol.md lists every key expression and
field. `decode` checks the version, the kind, every field's type, every array's dtype,
shape and byte count, that floats are finite, and that the arrays of one message agree in
batch size (and in width, where the receiver says what it expects). Anything else raises
`WireError`. `RejectCounter` turns those errors into counts, logging once per
(sender, kind), so a receiver's callback never raises and nothing malformed
reaches a replay buffer.
"""
from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field

import msgpack
import numpy as np

PROTOCOL_VERSION = 2  # 2: transitions carry `seq`, and the learner acknowledges them (`acks`)
DTYPES = {"<f4", "<f8", "<i4", "<i8", "|u1", "|b1"}
MAX_ACK_ENTRIES = 4096  # actor ids in one `acks` message
# The largest message a receiver decodes, by default: the biggest genuine one, an `agent`
# (actor and two critics of 256x256, about 2.3 MB) or a transitions batch, is far below it.
# Each role's --max-message-mb sets its own (at least MIN_MESSAGE_BYTES).
MAX_MESSAGE_BYTES = 16 * 2**20
MIN_MESSAGE_BYTES = 4 * 2**20  # an agent must still pass
# SAC updates between two `weights` broadcasts of a distributed run (--broadcast-every)
BROADCAST_EVERY = 50
# An actor's running training counts (`actor_stats`): `arm_collisions` are the collisions
# in which an arm link, not only the tool, touched an obstacle; `branch_switches` the
# joint targets on another IK branch than the one before (ur5_kinematics.branch_of).
EPISODE_COUNTS = ("episodes", "successes", "collisions", "arm_collisions", "violations", "branch_switches", "steps")
# Counts that may never be negative, and those bounded by a message's `episodes`
COUNTS = {"actor_stats": EPISODE_COUNTS + ("weights_received",),
          "supervisor_stats": ("actors", "restarts"), "validation": ("episodes", "successes")}
PER_EPISODE = {"actor_stats": ("successes", "collisions", "arm_collisions", "violations"), "validation": ("successes",)}
log = logging.getLogger("cbl.wire")


class WireError(ValueError):
    """A message that must be dropped: the reason is short and stable (it is a count key)."""


# ----------------------------------------------------------------------------- key expressions
def key(run: str, *parts) -> str:
    """`cbl/<run>/<part>/...`. A part may be the wildcard `*` or `**`, and the run `*`
    (for subscribers and queries across runs); otherwise neither the run id nor a part may
    contain '/', '*', '$', '#', '?' or spaces."""
    for i, p in enumerate((run, *parts)):
        p = str(p)
        if p == "*" or (i > 0 and p == "**"):
            continue
        if not p or any(c in p for c in "/*$#? "):
            raise ValueError(f"bad key expression part {p!r}")
    return "/".join(["cbl", run, *map(str, parts)])


# ----------------------------------------------------------------------------- arrays
def pack_array(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a)
    dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
    a = a.astype(dt, copy=False)
    return {"dtype": dt.str, "shape": list(a.shape), "data": a.tobytes()}


def unpack_array(d, name: str) -> np.ndarray:
    if not isinstance(d, dict) or set(d) != {"dtype", "shape", "data"}:
        raise WireError(f"{name}: not an array")
    dtype, shape, data = d["dtype"], d["shape"], d["data"]
    if dtype not in DTYPES:
        raise WireError(f"{name}: dtype {dtype!r} not allowed")
    if (not isinstance(shape, list) or len(shape) > 4
            or not all(isinstance(s, int) and 0 <= s < 2**31 for s in shape)):
        raise WireError(f"{name}: bad shape")
    if not isinstance(data, (bytes, bytearray)):
        raise WireError(f"{name}: data is not bytes")
    dt = np.dtype(dtype)
    if len(data) != dt.itemsize * math.prod(shape):
        raise WireError(f"{name}: {len(data)} bytes do not make shape {shape} of {dtype}")
    a = np.frombuffer(data, dtype=dt).reshape(shape)
    if dt.kind == "f" and not np.isfinite(a).all():
        raise WireError(f"{name}: NaN or infinite values")
    return a


# ----------------------------------------------------------------------------- messages
# kind -> {field: type}; "array" fields are numpy arrays.
SCHEMAS = {
    "transitions": {"run": str, "actor_id": str, "stream": int, "seq": int, "episode_ids": "array", "weights_version": int,
                    "obs": "array", "actions": "array", "rewards": "array", "next_obs": "array",
                    "dones": "array"},
    # epoch: when the learner process started (ms since 1970): a restarted learner's weights
    # are newer than any of its predecessor's, whatever their versions
    "weights": {"run": str, "epoch": int, "version": int, "sent_at": float, "tensors": dict},
    # the whole agent (actor, critics, temperature) for the bridge's few-shot refinement
    "agent": {"run": str, "version": int, "updates": int, "sac_config": dict, "tensors": dict},
    "actor_stats": {"run": str, "actor_id": str, "episodes": int, "successes": int,
                    "collisions": int, "arm_collisions": int, "violations": int, "branch_switches": int,
                    "steps": int, "steps_per_s": float, "paced_s": float,
                    "weights_version": int, "weights_received": int, "weights_latency_s": float},
    "control": {"run": str, "command": str},
    # per actor id: the highest contiguous seq stored, and stored and checkpointed (cbl_core.delivery)
    "acks": {"run": str, "stored": dict, "acked": dict, "streams": dict},
    # config: the run's settings (cbl_core.run_config.RunConfig.to_dict)
    "run_config": {"run": str, "task": str, "method": str, "seed": int, "skill_model": dict,
                   "episode_config": dict, "policy_spec": dict, "validation": dict, "config": dict},
    # updates_owed: the updates its rate limiter allows and it has not yet run; an actor
    # waits before its next episode while that exceeds max_updates_owed (learner/learner.py)
    "learner_status": {"run": str, "version": int, "updates": int, "updates_owed": int, "max_updates_owed": int,
                       "transitions": int,
                       "replay_size": int, "episodes": int, "successes": int, "rejected_messages": int,
                       "duplicates": int, "out_of_order": int,
                       "actor_restarts": int, "policy_lag": dict, "uptime_s": float},
    "supervisor_stats": {"run": str, "supervisor_id": str, "actors": int, "restarts": int},
    "validation": {"run": str, "actor_id": str, "weights_version": int, "episodes": int,
                   "successes": int},
}
CONTROL_COMMANDS = {"stop"}  # the learner checkpoints on its own timer; actors only stop


@dataclass
class Message:
    kind: str
    sender: str
    fields: dict = field(default_factory=dict)

    def __getitem__(self, k):
        return self.fields[k]


def encode(kind: str, sender: str, **fields) -> bytes:
    if kind not in SCHEMAS:
        raise ValueError(f"unknown message kind {kind!r}")
    out = {"v": PROTOCOL_VERSION, "kind": kind, "sender": sender}
    for k, v in fields.items():
        if isinstance(v, np.ndarray):
            v = pack_array(v)
        elif k == "tensors":
            v = {name: pack_array(np.asarray(t)) for name, t in v.items()}
        out[k] = v
    return msgpack.packb(out, use_bin_type=True)


def decode(payload: bytes, expect_kind: str | None = None, dims: dict | None = None,
           max_bytes: int = MAX_MESSAGE_BYTES) -> Message:
    """Decode and validate. `dims` may fix widths, e.g. {"obs": 6, "actions": 35}."""
    if len(payload) > max_bytes:
        raise WireError(f"over {max_bytes} bytes")
    try:
        d = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception:  # msgpack raises several types for garbage
        raise WireError("undecodable bytes") from None
    if not isinstance(d, dict):
        raise WireError("not a map")
    if d.get("v") != PROTOCOL_VERSION:
        raise WireError(f"protocol version {d.get('v')!r}, expected {PROTOCOL_VERSION}")
    kind, sender = d.get("kind"), d.get("sender")
    if kind not in SCHEMAS:
        raise WireError(f"unknown kind {kind!r}")
    if expect_kind is not None and kind != expect_kind:
        raise WireError(f"kind {kind!r} where {expect_kind!r} was expected")
    if not isinstance(sender, str) or not sender:
        raise WireError("no sender")
    fields = {}
    for name, typ in SCHEMAS[kind].items():
        if name not in d:
            raise WireError(f"missing field {name}")
        v = d[name]
        if typ == "array":
            v = unpack_array(v, name)
        elif typ is float:
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise WireError(f"{name}: not a finite number")
            v = float(v)
        elif not isinstance(v, typ) or (typ is int and isinstance(v, bool)):
            raise WireError(f"{name}: not {typ.__name__}")
        fields[name] = v
    if kind == "transitions":
        if fields["seq"] < 0:
            raise WireError("negative seq")
        _check_transitions(fields, dims or {})
    elif kind == "acks":
        for name in ("stored", "acked", "streams"):
            m = fields[name]
            if len(m) > MAX_ACK_ENTRIES or not all(
                    isinstance(k, str) and k and isinstance(v, int) and not isinstance(v, bool) and v >= -1
                    for k, v in m.items()):
                raise WireError(f"{name}: not a map of actor id to int")
    elif kind in ("weights", "agent"):
        if fields["version"] < 0:
            raise WireError(f"negative {kind} version")
        fields["tensors"] = {str(k): unpack_array(v, f"tensors.{k}") for k, v in fields["tensors"].items()}
    elif kind == "control" and fields["command"] not in CONTROL_COMMANDS:
        raise WireError(f"unknown control command {fields['command']!r}")
    if any(fields[c] < 0 for c in COUNTS.get(kind, ())):
        raise WireError("a negative count")
    if any(fields[c] > fields["episodes"] for c in PER_EPISODE.get(kind, ())):
        raise WireError("more outcomes than episodes")
    return Message(kind, sender, fields)


def _check_transitions(f: dict, dims: dict) -> None:
    b = len(f["rewards"])
    want = {"obs": 2, "actions": 2, "next_obs": 2, "rewards": 1, "dones": 1, "episode_ids": 1}
    for name, ndim in want.items():
        a = f[name]
        if a.ndim != ndim or a.shape[0] != b:
            raise WireError(f"{name}: shape {a.shape} does not match a batch of {b}")
        width = dims.get(name, dims.get("obs") if name == "next_obs" else None)
        if width is not None and a.shape[1] != width:
            raise WireError(f"{name}: width {a.shape[1]}, expected {width}")
    if f["obs"].shape != f["next_obs"].shape:
        raise WireError("obs and next_obs differ in shape")
    if b == 0:
        raise WireError("empty batch")


class RejectCounter:
    """Counts rejected messages by (sender, kind, reason); logs once per (sender, kind).
    `max_bytes`: the largest message this receiver decodes (None: MAX_MESSAGE_BYTES)."""

    def __init__(self, logger: logging.Logger = log, max_bytes: int | None = None):
        max_bytes = MAX_MESSAGE_BYTES if max_bytes is None else max_bytes
        if max_bytes < 1024:
            raise ValueError(f"the message size limit must be at least 1024 bytes, got {max_bytes}")
        self.max_bytes = int(max_bytes)
        self.counts: Counter = Counter()
        self.logger = logger
        self._logged: set = set()

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def reject(self, sender: str, kind: str, reason: str) -> None:
        if (sender, kind) not in self._logged:
            self._logged.add((sender, kind))
            self.logger.warning("rejected %s message from %s: %s (further ones are only counted)",
                                kind, sender, reason)
        self.counts[(sender, kind, reason)] += 1

    def decode(self, payload: bytes, expect_kind: str, sender_hint: str = "?", dims=None,
               run: str | None = None) -> Message | None:
        """decode(), but a bad message is counted and None returned: safe in a callback.
        With `run`, a message of another run is one too."""
        try:
            m = decode(payload, expect_kind, dims, self.max_bytes)
        except WireError as e:
            self.reject(sender_hint, expect_kind, str(e))
            return None
        except Exception as e:  # noqa: BLE001 - a callback must never raise
            self.reject(sender_hint, expect_kind, f"unexpected {e.__class__.__name__}")
            return None
        if run is not None and m.fields.get("run") != run:
            self.reject(sender_hint, expect_kind, "another run")
            return None
        return m
