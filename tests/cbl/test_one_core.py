"""One training core for both transports: `train_local` over the in-process bus and the
same loop with the learner and the actor on two real Zenoh sessions over loopback give
the same run (same seed: same transitions, updates, weights, metrics and selection)."""
from dataclasses import replace

import pytest
import torch

import actors  # noqa: F401
from cbl.run.launcher import train_local
from cbl_core.run_config import RunConfig
from cbl_core.checkpoint import load_checkpoint
from learner.configs import sac_config
from learner.metrics import read_metrics

# simulator episodes, demonstrations or training: not in make test-fast
pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("small_world")]

TASK = "CBL-CubePushSimple-v0"
SAME = ["episodes", "transitions", "updates", "weights_version", "success_rate", "collision_rate",
        "violation_rate", "alpha", "validation_success"]


def test_in_process_and_zenoh_runs_are_the_same(tmp_path):
    cfg = replace(sac_config("sac-gmm"), hidden=32, batch_size=8, learning_starts=8)
    runs = {}
    for transport in ("inprocess", "zenoh"):
        out = tmp_path / transport
        summary = train_local(RunConfig(task=TASK, method="sac-gmm", episodes=10, seed=3, run_dir=str(out), local=True),
                              progress=False, log_every=2, sac_config=cfg, validate_every=5, validate_episodes=2, transport=transport)
        runs[transport] = (summary, read_metrics(out), load_checkpoint(out / "policy.pt"))
    (s1, m1, c1), (s2, m2, c2) = runs["inprocess"], runs["zenoh"]
    assert s1["updates"] > 20 and s1["episodes"] == 10 and s1["rejected_messages"] == 0
    assert [int(r["episodes"]) for r in m1] == [2, 4, 6, 8, 10]
    assert [r["validation_success"] is not None for r in m1] == [False, False, True, False, True]
    assert [{k: r[k] for k in SAME} for r in m1] == [{k: r[k] for k in SAME} for r in m2]
    for k in ("episodes", "successes", "transitions", "updates", "weights_version"):
        assert c1["counters"][k] == c2["counters"][k], k
    assert c1["selection"] == c2["selection"]
    for name in ("actor", "critic"):
        a, b = c1["sac"][name], c2["sac"][name]
        assert all(torch.equal(a[k], b[k]) for k in a), name
    assert not torch.equal(c1["sac"]["actor"]["mean.weight"], torch.zeros_like(c1["sac"]["actor"]["mean.weight"]))
