"""`cbl bench scale`: simulated actors through the real wire and delivery code against a
real learner over Zenoh (the figures themselves are measurements: docs/results.md)."""
import json
import threading
import time

import pytest

from cbl.bench.scale import ack_cost_ms, classify, report_lines, verdicts
from cbl.bench.scale_load import run_load
from cbl_core.zenoh_session import free_local_endpoint
from helpers import run_cli
from learner.learner import Learner
from small_learner import CFG, RUN_CONFIG

pytestmark = pytest.mark.slow  # Zenoh sessions and seconds of load


def test_simulated_actors_deliver_everything_to_a_real_learner():
    ep = free_local_endpoint()
    learner = Learner("t1", RUN_CONFIG, CFG, {"listen": [ep]}, broadcast_every=10)
    stop = threading.Event()

    def loop():  # the learner's own loop in little: ingest, update, ack
        last = 0.0
        while not stop.is_set():
            learner.step()
            if time.monotonic() - last > 0.2:
                last = time.monotonic()
                learner.publish_acks()
            time.sleep(0.002)
    t = threading.Thread(target=loop, daemon=True)
    t.start()
    try:
        r = run_load(ep, "t1", actors=20, rate=40.0, seconds=2.0, warmup=1.0, per_session=8)
    finally:
        stop.set()
        t.join(5)
        learner.close()
    assert r["sessions"] == 3 and r["actors"] == 20
    assert 0.7 * r["nominal_per_s"] <= r["offered_per_s"] <= 1.3 * r["nominal_per_s"], r
    assert r["stored_per_s"] > 0 and r["updates_per_s"] > 0 and r["backlog_s"] < 2.0, r
    # Nothing lost, nothing doubled: every sender's messages are the learner's, in order.
    assert r["unstored_messages"] == 0 and r["actors_short"] == 0 and r["rejected"] == 0, r
    stored = learner.ledger.stored
    assert sorted(stored) == sorted(f"sim{i}" for i in range(20))
    assert sum(v + 1 for v in stored.values()) == r["sent_messages"] and learner.ledger.duplicates == 0
    assert r["ack_bytes"] > 20 * 3 * 8 and r["weights_bytes_per_s"] > 0 and r["weights_latency_ms"]["n"] >= 1


def test_ack_cost_and_the_verdict():
    assert 0 < ack_cost_ms(4, repeats=3) and 0 < ack_cost_ms(512, repeats=3)

    def row(n, stored, offered, learner=0.9, load=0.3, unstored=0):
        return classify({"via": "direct", "actors": n, "stored_per_s": stored, "offered_per_s": offered,
                         "nominal_per_s": n * 25.0, "learner_cores": learner, "load_cores": load,
                         "router_cores": None, "unstored_messages": unstored, "backlog_s": 0.5})
    v = verdicts([row(1, 25, 25), row(64, 1600, 1600), row(256, 3000, 6400, learner=0.99)], 25.0)["direct"]
    assert (v["served"], v["broke_at"], v["load_limit_at"]) == (64, 256, None)
    assert "one learner serves 64 actors at 25 transitions/s each" in v["line"] and "the learner used 0.99" in v["line"]
    v = verdicts([row(8, 200, 200, unstored=3)], 25.0)["direct"]
    assert (v["served"], v["broke_at"]) == (0, 8)  # a message not stored is a break, whatever the rate
    # A count whose load the generator could not make measures the generator, not the learner.
    v = verdicts([row(512, 12800, 12800), row(2048, 13, 13, load=1.2)], 25.0)["direct"]
    assert (v["served"], v["broke_at"], v["load_limit_at"]) == (512, None, 2048)
    assert "from 2048 actors on, the load generator could not make the load" in v["line"]


@pytest.mark.long  # ~30 s: a learner process, a router and the load process
def test_cbl_bench_scale_through_a_router(tmp_path):
    png = tmp_path / "scale.png"
    rc, out, err = run_cli("bench", "scale", "--actors", "2", "--seconds", "2", "--via", "router", "--json",
                           "--plot", str(png), timeout=400)
    assert rc == 0, err
    res = json.loads(out)
    (r,) = res["rows"]
    assert r["via"] == "router" and r["actors"] == 2 and r["router_cores"] is not None
    assert r["stored_per_s"] > 0 and r["unstored_messages"] == 0 and r["learner_rss_mib"] > 0, r
    assert res["verdict"]["router"]["line"].startswith("one learner serves")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and len(report_lines(res)) == 4
