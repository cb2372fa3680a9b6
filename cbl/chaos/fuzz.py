"""`cbl chaos --case fuzz`: fuzzed messages on every key the learner, the actors and the
bridge subscribe to, over real Zenoh on loopback, into a real `Learner`, a real `Actor`
(with its ManiSkill scene) and the bridge's real `LearnerLink`.

Each key gets `n` messages made from a genuine one of its kind, cycling through the
families in `FAMILIES`: random bytes, truncated msgpack, a wrong protocol version, a
missing field, a field of the wrong type, arrays of a wrong shape or dtype, NaN and
infinity, oversized payloads (one in 2,000 over `wire.MAX_MESSAGE_BYTES`, the others
claiming huge shapes), and forged content (another run, replayed or forged sequence
numbers, acks of what was never sent, outcomes beyond the episodes, foreign tensors).

A key passes when its receiver accounted for every message (rejected, or dropped as a
duplicate or out-of-order transitions message), nothing reached the replay, and the
receiver still works afterwards (the learner stores a genuine message, the actor runs an
episode whose transitions the learner stores, the bridge takes a genuine agent).
"""
from __future__ import annotations

import time

import msgpack
import numpy as np

from cbl_core import wire
from cbl_core.waiting import wait_until

FAMILIES = ("random-bytes", "truncated", "wrong-version", "missing-field", "wrong-type", "wrong-shape",
            "wrong-dtype", "non-finite", "oversized", "forged")
HUGE_EVERY = 2000  # one really oversized payload in this many messages


def _arrays(d: dict) -> list:
    """(container, key) of every packed array in a raw message map."""
    out = [(d, k) for k, v in d.items() if isinstance(v, dict) and set(v) == {"dtype", "shape", "data"}]
    if isinstance(d.get("tensors"), dict):
        out += [(d["tensors"], k) for k in d["tensors"]]
    return out


def mutate(valid: bytes, i: int, rng: np.random.Generator, forged) -> bytes:
    """The i-th fuzzed variant of `valid`; `forged(i, raw)` gives the kind's forged ones."""
    family = FAMILIES[i % len(FAMILIES)]
    if family == "random-bytes":
        return rng.bytes(int(rng.integers(0, 3000)))
    if family == "truncated":
        return valid[:int(rng.integers(0, len(valid)))]
    d = msgpack.unpackb(valid, raw=False)
    fields = [k for k in d if k not in ("v", "kind", "sender")]
    arrays = _arrays(d)
    if family == "wrong-version":
        d["v"] = [1, 3, -1, "2", None, 2.0][i % 6]
    elif family == "missing-field":
        del d[fields[int(rng.integers(len(fields)))]]
    elif family == "wrong-type":
        d[fields[int(rng.integers(len(fields)))]] = ["x", [1], {"a": "1"}, True, None, b"\x00"][i % 6]
    elif family == "wrong-shape" and arrays:
        c, k = arrays[int(rng.integers(len(arrays)))]
        c[k]["shape"] = [[], [0], [-1], [7, 7, 7, 7, 7], [2 ** 40], "3", [1.5]][i % 7] if i % 2 else \
            list(c[k]["shape"]) + [3]
    elif family == "wrong-dtype" and arrays:
        c, k = arrays[int(rng.integers(len(arrays)))]
        c[k]["dtype"] = ["<f2", "|O", "<U8", ">f4", "float32", 7][i % 6]
    elif family == "non-finite":
        floats = [(c, k) for c, k in arrays if c[k]["dtype"] in ("<f4", "<f8")]
        bad = [np.nan, np.inf, -np.inf][i % 3]
        if floats:
            c, k = floats[int(rng.integers(len(floats)))]
            a = np.frombuffer(c[k]["data"], c[k]["dtype"]).copy()
            if a.size:
                a[int(rng.integers(a.size))] = bad
                c[k]["data"] = a.tobytes()
            else:
                c[k]["shape"] = list(c[k]["shape"]) + [1]
        else:
            num = [k for k in fields if isinstance(d[k], (int, float)) and not isinstance(d[k], bool)]
            d[num[int(rng.integers(len(num)))] if num else fields[0]] = bad
    elif family == "oversized":
        if i % HUGE_EVERY == len(FAMILIES) - 2:
            d["padding"] = bytes(wire.MAX_MESSAGE_BYTES)
        elif arrays:
            c, k = arrays[int(rng.integers(len(arrays)))]
            c[k]["shape"] = [2 ** 31, 2 ** 31]
        else:
            d[fields[0]] = "x" * 100_000 if isinstance(d[fields[0]], str) else list(range(100_000))
    else:  # forged, or a family the message has nothing for
        return forged(i, d)
    return msgpack.packb(d, use_bin_type=True)


def pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


class KeyResult:
    """What one key's receiver made of its fuzzed messages."""

    def __init__(self, key: str, receiver: str, sent: int, accounted: int, replay_before: int, replay_after: int,
                 works: bool, seconds: float):
        self.row = {"key": key, "receiver": receiver, "sent": sent, "accounted": accounted,
                    "replay_touched": replay_after != replay_before, "still_works": works,
                    "seconds": round(seconds, 1)}
        self.row["passed"] = accounted == sent and not self.row["replay_touched"] and works


def wait_for(cond, seconds: float, poll=lambda: None) -> bool:
    return wait_until(cond, seconds, poll_s=0.02, on_poll=poll)


def _genuine(run: str, spec: dict, seq: int = 0, sender: str = "f0") -> dict:
    """Genuine messages of every kind the receivers take, as fields."""
    b, od, ad = 3, int(spec["obs_dim"]), int(spec["act_dim"])
    r = np.random.default_rng(seq)
    return {
        "transitions": dict(run=run, actor_id=sender, stream=1, seq=seq, episode_ids=np.zeros(b, np.int64), weights_version=0,
                            obs=r.random((b, od), np.float32), actions=r.random((b, ad), np.float32),
                            rewards=r.random(b, np.float32), next_obs=r.random((b, od), np.float32),
                            dones=np.zeros(b, np.float32)),
        "actor_stats": dict(run=run, actor_id=sender, episodes=3, successes=1, collisions=0, arm_collisions=0, violations=0,
                            branch_switches=0, steps=30,
                            steps_per_s=10.0, paced_s=0.0, weights_version=0, weights_received=1, weights_latency_s=0.01),
        "supervisor_stats": dict(run=run, supervisor_id=sender, actors=2, restarts=0),
        "validation": dict(run=run, actor_id=sender, weights_version=0, episodes=20, successes=5),
        "control": dict(run=run, command="stop"),
        "acks": dict(run=run, stored={}, acked={}, streams={}),
    }


def _forger(kind: str, run: str, spec: dict, genuine: bytes, sender: str, stream: int = 0):
    """forged(i, raw) for one kind: what a confused or hostile peer might send that still
    decodes, each of which its receiver must refuse."""
    def forged(i: int, d: dict) -> bytes:
        j = i // len(FAMILIES)
        if j % 3 == 0 and "run" in d:
            d["run"] = "another-run"
        elif kind == "transitions":
            if j % 3 == 1:
                return genuine  # a replay: a duplicate
            d["seq"] = [10 ** 6 + j, -1 - j][j % 2]  # out of order, or negative
            if j % 4 == 2:
                d["actor_id"] = "someone-else"
        elif kind in ("actor_stats", "validation"):
            d["successes"] = d["episodes"] + 1 + j if j % 3 == 1 else -1
        elif kind == "supervisor_stats":
            d["restarts"] = -1 - j if j % 3 == 1 else d["restarts"]
            d["supervisor_id"] = "someone-else" if j % 3 == 2 else d["supervisor_id"]
        elif kind == "acks":
            d["acked"] = {sender: 10 ** 6 + j} if j % 3 == 1 else {sender: 5}
            d["stored"] = {sender: 10 ** 6 + j} if j % 3 == 1 else {sender: 2}  # acked past stored
            d["streams"] = {sender: stream}
        elif kind == "control":
            d["command"] = ["pause", "", "stop "][j % 3]
        elif kind in ("weights", "agent"):
            name = next(iter(d["tensors"]))
            d["tensors"][name] = wire.pack_array(np.zeros((3, 3), np.float32)) if j % 3 == 1 else d["tensors"][name]
            d["version"] = -1 - j if j % 3 == 2 else d["version"]
        return pack(d)
    return forged


def _fuzz_key(put, key: str, receiver: str, genuine: bytes, forged, n: int, rng, accounted, replay, works,
              poll=lambda: None) -> dict:
    t0, a0, r0 = time.monotonic(), accounted(), replay()
    for i in range(n):
        put(mutate(genuine, i, rng, forged))
        if i % 200 == 0:
            poll()
    wait_for(lambda: accounted() - a0 >= n, 60.0, poll)
    return KeyResult(key, receiver, n, accounted() - a0, r0, replay(), bool(works()), time.monotonic() - t0).row


def case_fuzz(run_dir, n: int = 10_000, progress: bool = True) -> dict:
    """Fuzz every key (module docstring); returns {"passed", "keys": [row per key], ...}."""
    from actors.actor_process import Actor
    from cbl.chaos.harness import METHOD, TASK
    from cbl.run.launcher import make_run_config
    from cbl_core.run_config import RunConfig
    from cbl_core.errors import CBLError
    from cbl_core.transport import ZenohTransport
    from cbl_core.zenoh_session import free_local_endpoint
    from learner.learner import Learner

    say = print if progress else (lambda *a, **k: None)
    rng = np.random.default_rng(0)
    run = "fuzz"
    run_config, sac_cfg = make_run_config(RunConfig(task=TASK, method=METHOD), progress=False)
    spec = run_config["policy_spec"]
    endpoint = free_local_endpoint()
    learner = Learner(run, run_config, sac_cfg, {"listen": [endpoint]}, broadcast_every=None, seed=0)
    fz, actor_link = ZenohTransport(connect=[endpoint]), ZenohTransport(connect=[endpoint])
    actor = None
    rows = []
    try:
        actor = Actor(run, "a0", actor_link, 0, run_config)
        g = _genuine(run, spec)
        put_t = fz.publisher(wire.key(run, "transitions", "f0"))
        first = wire.encode("transitions", "f0", **g["transitions"])
        time.sleep(1.0)  # the links come up
        put_t(first)
        if not wait_for(lambda: learner.replay.inserted == 3, 20.0, learner.ingest):
            raise CBLError("fuzz: the learner never stored a genuine message")
        learned = lambda: learner.rejects.total + learner.ledger.duplicates + learner.ledger.out_of_order  # noqa: E731
        inserted = lambda: learner.replay.inserted  # noqa: E731

        def learner_works():  # the next genuine message is stored
            nxt = wire.encode("transitions", "f0", **_genuine(run, spec, seq=learner.ledger.stored["f0"] + 1)["transitions"])
            before = learner.replay.inserted
            put_t(nxt)
            return wait_for(lambda: learner.replay.inserted == before + 3, 10.0, learner.ingest)

        for kind, parts in (("transitions", ("transitions", "f0")), ("actor_stats", ("stats", "actor", "f0")),
                            ("supervisor_stats", ("stats", "supervisor", "f0")), ("validation", ("validation", "f0"))):
            key = wire.key(run, *parts)
            genuine = first if kind == "transitions" else wire.encode(kind, "f0", **g[kind])
            say(f"fuzz: {n} messages on {key} (learner)", flush=True)
            rows.append(_fuzz_key(put_t if kind == "transitions" else fz.publisher(key), key, "learner", genuine,
                                  _forger(kind, run, spec, genuine, "f0"), n, rng, learned, inserted, learner_works,
                                  learner.ingest))
        agent = learner.latest_agent  # a genuine agent, for the bridge's part
        weights = learner.latest_weights

        def actor_works():  # an episode whose transitions the learner stores
            before, sent = learner.replay.inserted, actor.sent["transitions"]
            actor.run_episode()
            new = actor.sent["transitions"] - sent
            return new > 0 and wait_for(lambda: learner.replay.inserted - before == new, 10.0, learner.ingest)

        ga = g["acks"]
        for kind, genuine in (("weights", weights), ("control", wire.encode("control", "learner", **g["control"])),
                              ("acks", wire.encode("acks", "learner", **ga))):
            key = wire.key(run, kind)
            say(f"fuzz: {n} messages on {key} (actor)", flush=True)
            rows.append(_fuzz_key(fz.publisher(key), key, "actor", genuine,
                                  _forger(kind, run, spec, genuine, "a0", actor.transitions.stream),
                                  n, rng, lambda: actor.rejects.total, inserted,
                                  lambda: not actor.stop.is_set() and actor_works()))
    finally:
        if actor is not None:
            actor.close()
        actor_link.close()
        fz.close()
        learner.close()
    rows += _fuzz_bridge(run_config, agent, n, rng, say)
    return {"passed": all(r["passed"] for r in rows), "messages": sum(r["sent"] for r in rows),
            "accounted": sum(r["accounted"] for r in rows), "keys": rows}


def _fuzz_bridge(run_config: dict, agent: bytes, n: int, rng, say) -> list:
    """The bridge's keys: `acks` for its transitions, and the replies to its agent query,
    from a stand-in learner session that serves the run's config and fuzzed agents."""
    from bridge.learner_link import LearnerLink
    from cbl_core.errors import CBLError
    from cbl_core.transport import ZenohTransport
    from cbl_core.zenoh_session import free_local_endpoint

    run = "fuzz-bridge"
    endpoint = free_local_endpoint()
    srv = ZenohTransport(listen=[endpoint])
    srv.token(wire.key(run, "alive", "learner"))
    srv.serve(wire.key(run, "run_config"), lambda: wire.encode("run_config", "learner", run=run, **{
        k: run_config[k] for k in ("task", "method", "seed", "skill_model", "episode_config", "policy_spec",
                                   "validation", "config")}))
    d = msgpack.unpackb(agent, raw=False)
    d["run"] = run
    genuine = pack(d)
    replies = {"next": genuine}
    srv.serve(wire.key(run, "agent", "latest"), lambda: replies["next"])
    link = LearnerLink(endpoint, run_config["task"], run_config["method"])
    rows = []
    try:
        def takes_agent() -> bool:
            replies["next"] = genuine
            return link.newest_agent(timeout=5.0)["version"] >= 0

        key = wire.key(run, "acks")
        say(f"fuzz: {n} messages on {key} (bridge)", flush=True)
        ga = wire.encode("acks", "learner", run=run, stored={}, acked={}, streams={})
        put_acks = srv.publisher(key)
        # the routes first: a genuine ack heard, and an agent taken (a put before the
        # subscriber's declaration reaches the publisher goes nowhere, and is no test)
        if not (wait_for(lambda: link.transitions.spool.acks > 0, 20.0, lambda: put_acks(ga)) and takes_agent()):
            raise CBLError("fuzz: the bridge's link to the stand-in learner never came up")
        rows.append(_fuzz_key(put_acks, key, "bridge", ga,
                              _forger("acks", run, {}, ga, link.bridge_id, link.transitions.stream), n,
                              rng, lambda: link.rejects.total, lambda: 0, takes_agent))
        forged = _forger("agent", run, {}, genuine, link.bridge_id)

        def answer(payload: bytes) -> None:  # one query, one fuzzed reply
            replies["next"] = payload
            try:
                link.newest_agent(timeout=2.0)
            except CBLError:
                pass
        key = wire.key(run, "agent", "latest")
        say(f"fuzz: {n} replies on {key} (bridge)", flush=True)
        rows.append(_fuzz_key(answer, key, "bridge", genuine, forged, n, rng, lambda: link.rejects.total,
                              lambda: 0, takes_agent))
    finally:
        link.close()
        srv.close()
    return rows
