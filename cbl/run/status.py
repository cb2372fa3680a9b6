"""What `cbl status` reads of a live run: its actors from liveliness, the learner's counters
from its `status` queryable (docs/wire-protocol.md)."""
from __future__ import annotations

import time

from cbl_core.errors import CBLError


def query_status(zenoh_args: dict, run: str | None = None, timeout: float = 3.0) -> dict:
    """A live run's state: actors from liveliness, counters from the learner's queryable."""
    from cbl_core import wire
    from cbl_core.zenoh_session import open_session

    session = open_session(**zenoh_args)
    try:
        time.sleep(0.3)  # let the links come up before asking
        # One liveliness snapshot for runs, learner and actors, so they cannot disagree.
        tokens = [str(r.ok.key_expr).split("/") for r in
                  session.liveliness().get(wire.key("*", "alive", "**"), timeout=timeout) if r.ok is not None]
        runs = sorted({t[1] for t in tokens if t[2:] == ["alive", "learner"]})
        if run is None:
            if not runs:
                raise CBLError("no live cbl run (no learner liveliness token) via "
                               + " ".join(zenoh_args.get("connect") or zenoh_args.get("listen") or ["the config"]))
            if len(runs) > 1:
                raise CBLError(f"several runs are live ({', '.join(runs)}); choose one with --run")
            run = runs[0]
        actors = sorted(t[4] for t in tokens if t[1] == run and len(t) == 5 and t[2:4] == ["alive", "actor"])
        rejects = wire.RejectCounter()
        st = None
        for r in session.get(wire.key(run, "status"), timeout=timeout):
            if r.ok is not None:
                st = rejects.decode(r.ok.payload.to_bytes(), "learner_status", "learner", run=run) or st
    finally:
        session.close()
    # Alive: its token and its own answer (a token alone any peer of an open network may declare).
    out = {"run": run, "learner_alive": run in runs and st is not None, "live_actors": len(actors), "actors": actors}
    if st is None:
        return {**out, "learner_version": None, "transitions": None, "rejected_messages": None,
                "policy_lag": None}
    f = st.fields
    return {**out, "learner_version": f["version"], "transitions": f["transitions"], "updates": f["updates"],
            "updates_owed": f["updates_owed"], "max_updates_owed": f["max_updates_owed"],
            "replay_size": f["replay_size"], "episodes": f["episodes"],
            "success_rate": f["successes"] / max(1, f["episodes"]), "rejected_messages": f["rejected_messages"],
            "duplicates": f["duplicates"], "out_of_order": f["out_of_order"], "actor_restarts": f["actor_restarts"],
            "policy_lag": f["policy_lag"], "uptime_s": f["uptime_s"]}
