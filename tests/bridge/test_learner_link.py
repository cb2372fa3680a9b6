"""`cbl bridge --connect`: the bridge joins a live run over real Zenoh on loopback, refines
from the learner's newest agent (actor, critics, temperature) and feeds its rollouts to
that learner, which counts it as an actor; then the whole `cbl bridge` on the twin, and
its report."""
import json
import time

import numpy as np
import pytest
import torch

import actors  # noqa: F401
from actors.envs import eval_ic_seed
from actors.episode_rollout import run_episode
from actors.methods import make_method_env
from actors.skill_episode import default_config
from actors.skills import base_skill_model
from bridge.few_shot import FewShotConfig, FewShotRefiner
from bridge.learner_link import LearnerLink
from cbl.cli import main
from cbl.run.launcher import make_run_config
from cbl_core.run_config import RunConfig
from cbl_core.errors import CBLError
from cbl_core.transport import ZenohTransport
from helpers import free_port
from learner.learner import Learner

# simulator episodes, demonstrations or training: not in make test-fast
pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("small_world")]

TASK = "CBL-CubePushSimple-v0"


def _an_ic_the_gmm_fails() -> int:
    env = make_method_env(TASK, "sac-gmm", base_skill_model(TASK), default_config(TASK))
    zero = np.zeros(env.action_space.shape, np.float32)
    try:
        return next(s for s in (eval_ic_seed(0, i) for i in range(20))
                    if not run_episode(env, s, lambda o: zero)["success"])
    finally:
        env.close()


def _wait_for(cond, timeout=20.0):
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.1)
    return cond()


@pytest.mark.long  # ~15-20 s: make test-long (CI)
def test_the_bridge_refines_from_the_runs_agent_and_feeds_its_learner(tmp_path, capsys):
    failing = _an_ic_the_gmm_fails()
    run_config, sac_cfg = make_run_config(RunConfig(task=TASK, method="sac-gmm"), progress=False)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    learner = Learner("bridge-test", run_config, sac_cfg, ZenohTransport(listen=[endpoint]))
    link = refiner = None
    try:
        with torch.no_grad():  # an agent unlike a fresh one, so that taking it is visible
            for p in learner.sac.critic.parameters():
                p.add_(0.01)
            learner.sac.log_alpha.add_(0.5)
        learner.broadcast()
        link = LearnerLink(endpoint, TASK, "sac-gmm", bridge_id="bridge-0", wait=20)
        agent = link.newest_agent()
        assert agent["version"] == learner.version == 1 and link.run == "bridge-test"
        refiner = FewShotRefiner(TASK, None, "sac-gmm", FewShotConfig(updates_per_episode=8), agent=agent)
        start = refiner.starting_agent()
        for mine, theirs in ((start.critic, learner.sac.critic), (start.actor, learner.sac.actor)):
            assert all(torch.equal(a, b) for a, b in zip(mine.state_dict().values(), theirs.state_dict().values()))
        assert start.alpha == pytest.approx(learner.sac.alpha)

        refiner.on_rollout = link.publish_rollout
        res = refiner.run(failing, 2)
        assert res["zero_shot"] is False and link.sent > 0  # it explored, and published what it explored
        assert _wait_for(lambda: learner.received["transitions"] == link.sent)
        learner.ingest()
        assert len(learner.replay) == link.sent and learner.rejects.total == 0
        assert _wait_for(lambda: learner.actor_stats_copy().get("bridge-0", {}).get("episodes") == link.episodes)

        with pytest.raises(CBLError, match="trains sac-gmm on CBL-CubePushSimple-v0, not sac-gmm-hap"):
            LearnerLink(endpoint, TASK, "sac-gmm-hap", wait=10)

        # The whole `cbl bridge` on the twin, its mirror refining from the run's agent.
        capsys.readouterr()
        assert main(["bridge", "--task", TASK, "--robot", "twin", "--camera", "twin", "--method", "sac-gmm",
                     "--connect", endpoint, "--episodes", "1", "--refine-episodes", "1", "--run-dir", str(tmp_path),
                     "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        c = report["connect"]
        assert c["run"] == "bridge-test" and c["agent_version"] == 1 and c["agents_received"] == 2
        assert report["checkpoint"] is None
        ep, = report["episodes"]
        for key in ("success", "collision", "refusals", "watchdog_stops", "perception_error",
                    "refinement_seconds_per_batch", "ended_by", "hand_eye_mm", "hand_eye_max_mm"):
            assert key in ep
        assert set(report["total"]) >= {"success_rate", "collision_rate", "refusals", "watchdog_stops",
                                        "perception_error", "refinement_seconds_per_batch"}
        assert ep["batches"] >= 1 and ep["steps"] > 0
        assert ep["perception_error"]["object"]["median_xy_mm"] < 20.0
        assert ep["hand_eye_mm"] is not None and ep["hand_eye_mm"] < 15.0  # the tool marker agrees with the joints
        assert not (ep["ended_by"] or "").startswith("hand-eye")
        log = [json.loads(line) for line in (tmp_path / "run.jsonl").read_text().splitlines()]
        assert sum(line["kind"] == "command" for line in log) == ep["steps"]
        assert json.loads((tmp_path / "report.json").read_text())["episodes"] == report["episodes"]
    finally:
        for x in (refiner, link, learner):
            if x is not None:
                x.close()


def test_the_bridge_says_when_no_learner_answers():
    with pytest.raises(CBLError, match="no learner answered"):
        LearnerLink(f"tcp/127.0.0.1:{free_port()}", TASK, "sac-gmm", wait=1)


def test_an_agent_that_does_not_fit_the_run_is_counted_and_dropped():
    """A 'learner' that serves the run's configuration but a bad agent: the bridge says so
    in one line and counts the reply; it never loads it."""
    from cbl_core import wire

    run_config, sac_cfg = make_run_config(RunConfig(task=TASK, method="sac-gmm"), progress=False)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    fake = ZenohTransport(listen=[endpoint])
    link = None
    try:
        fake.token(wire.key("bad-run", "alive", "learner"))
        fake.serve(wire.key("bad-run", "run_config"), lambda: wire.encode("run_config", "learner", run="bad-run",
                                                                           **run_config))
        fake.serve(wire.key("bad-run", "agent", "latest"), lambda: wire.encode(
            "agent", "learner", run="bad-run", version=3, updates=10, sac_config=sac_cfg.to_dict(),
            tensors={"actor.trunk.0.weight": np.zeros((4, 4), np.float32), "log_alpha": np.zeros(1, np.float32)}))
        link = LearnerLink(endpoint, TASK, "sac-gmm", wait=20)
        with pytest.raises(CBLError, match="sent no agent"):
            link.newest_agent(timeout=3)
        assert link.rejects.total == 1 and link.version == -1
    finally:
        if link is not None:
            link.close()
        fake.close()
