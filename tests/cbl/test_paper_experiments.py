"""The paper's experiments end to end at tiny budgets: `cbl experiment table1 --quick`
(every method of one task through the distributed system, the table, its JSON and Fig. 4;
run again, it skips what is done) and `cbl experiment exploration`."""
import json
import time
from pathlib import Path

import pytest

from cbl.experiments.table1 import PAPER
from cbl_core.names import LEARNING, TABLE1_METHODS
from helpers import REPO, assert_one_line_error, run_cli, run_main

METHODS = TABLE1_METHODS["project"]

pytestmark = pytest.mark.slow  # simulator episodes, demonstrations or training: not in make test-fast

TASK = "CBL-CubePushSimple-v0"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.mark.experiment
def test_table1_quick_end_to_end_and_resumable(tmp_path):
    out = tmp_path / "t1"
    # A row built elsewhere (the committed drawer row) stays in the table this run rewrites.
    committed = json.loads((REPO / "results" / "table1.json").read_text())["tasks"]
    out.mkdir()
    (out / "table1.json").write_text(json.dumps({"tasks": {"CBL-DrawerPull-v0": committed["CBL-DrawerPull-v0"]}}))
    rc, stdout, err = run_cli("experiment", "table1", "--out", str(out), "--task", TASK, "--quick", "--json",
                              timeout=900)
    assert rc == 0, err
    res = json.loads(stdout)
    assert set(res["tasks"][TASK]) == set(METHODS)
    full = json.loads((out / "table1.json").read_text())
    assert full["tasks"]["CBL-DrawerPull-v0"] == committed["CBL-DrawerPull-v0"]
    assert "Drawer pulling" in (out / "table1.md").read_text()
    assert full["quick"] is True and full["settings"]["seeds"] == 1
    row = full["tasks"][TASK]
    for method in METHODS:
        runs = row["methods"][method]["runs"]
        assert len(runs) == 1 and 0.0 <= runs[0]["success"] <= 1.0
        if method in LEARNING:  # trained through the learner, for the quick budget
            assert runs[0]["episodes"] >= full["settings"]["episodes"] and runs[0]["train_seconds"] > 0
            assert (out / "runs" / TASK / method / "seed-0" / "policy.pt").is_file()
            assert (out / "policies" / f"{TASK}-{method}.pt").is_file()  # the median seed's
            assert row["methods"][method]["policy_seed"] == 0 and runs[0]["curve"]["episodes"]
            # Its training counts, and the final weights' validation after the learner stopped.
            assert 0 <= runs[0]["train_collisions"] <= runs[0]["episodes"]
            assert runs[0]["train_successes"] + runs[0]["train_collisions"] <= runs[0]["episodes"]
            # (only where some snapshot was validated: without one cbl eval takes the final weights)
            summary = json.loads((out / "runs" / TASK / method / "seed-0" / "summary.json").read_text())
            if summary["selection"] is not None:
                assert runs[0]["final_validation"]["episodes"] == full["settings"]["validation"]["episodes"]
            else:
                assert runs[0].get("final_validation") is None
        assert len(runs[0]["success_by_ic"]) == full["settings"]["eval_episodes"]
    assert 0.0 <= row["hand_written"] <= 1.0
    md = (out / "table1.md").read_text()
    assert "SAC-GMM-HAP" in md and "plain SAC" in md
    reference = [line for line in md.splitlines() if line.startswith("| hand-written refinement (not learned) |")]
    assert len(reference) == 1 and f"{100 * row['hand_written']:.0f}%" in reference[0]  # the reference row
    assert "ended in a collision" in md
    assert f"{100 * PAPER[TASK]['sac-gmm-hap']:.0f}%" in md  # the paper's figure beside ours
    assert (out / "fig4.png").read_bytes()[:8] == PNG_SIGNATURE

    # Run again: every run is finished, so nothing trains and the records stay as they were.
    marks = {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("eval.json")}
    t0 = time.perf_counter()
    rc, stdout, err = run_cli("experiment", "table1", "--out", str(out), "--task", TASK, "--quick", "--json",
                              timeout=600)
    assert rc == 0, err
    assert {p: p.stat().st_mtime_ns for p in (out / "runs").rglob("eval.json")} == marks
    assert json.loads(stdout)["tasks"] == res["tasks"]
    assert time.perf_counter() - t0 < 120

    # Another budget in the same folder would mix runs of two budgets in one table.
    rc, _, err = run_cli("experiment", "table1", "--out", str(out), "--task", TASK, "--quick",
                         "--episodes", "6", timeout=300)
    assert_one_line_error(rc, err)
    assert "use another --out" in err, err


@pytest.mark.experiment
def test_table1_quick_under_the_papers_settings(tmp_path):
    """`--settings paper` (issue 29): its six columns, each run trained and recorded under
    those settings, evaluated with and without noise; another settings' table is refused."""
    from cbl_core.checkpoint import load_checkpoint

    out = tmp_path / "t1-paper"
    rc, stdout, err = run_cli("experiment", "table1", "--out", str(out), "--task", TASK, "--quick",
                              "--settings", "paper", "--json", timeout=900)
    assert rc == 0, err
    assert set(json.loads(stdout)["tasks"][TASK]) == set(TABLE1_METHODS["paper"])
    full = json.loads((out / "table1.json").read_text())
    assert full["settings"]["name"] == "paper"
    for method, row in full["tasks"][TASK]["methods"].items():
        run = row["runs"][0]
        assert run["settings"] == "paper" and 0.0 <= run["success_noisy"] <= 1.0
        assert len(run["noisy_by_ic"]) == full["settings"]["eval_episodes"]
        if method in LEARNING and method != "sac":
            cfg = load_checkpoint(out / "runs" / TASK / method / "seed-0" / "policy.pt")["episode_config"]
            assert cfg["constraint_mode"] == "paper" and cfg["delta"]["position_bound"] == 0.15
    md = (out / "table1.md").read_text()
    assert "the paper's settings" in md and "SAC-GMM-HAP (paper's constraint)" in md
    assert "SAC-GMM-HAP + tool clearance (ours)" in md and "observation noise" in md
    assert (out / "fig4.png").read_bytes()[:8] == PNG_SIGNATURE
    rc, _, err = run_cli("experiment", "table1", "--out", str(out), "--task", TASK, "--quick", timeout=300)
    assert_one_line_error(rc, err)
    assert "paper settings" in err and "use another --out" in err, err


def test_table1_bad_input(tmp_path):
    for args, words in ((("--task", "CBL-Nope-v0"), "unknown task"), (("--seeds", "0"), "seeds"),
                        (("--episodes", "-3"), "episodes")):
        rc, _, err = run_main("experiment", "table1", "--out", str(tmp_path / "x"), *args)
        assert_one_line_error(rc, err)
        assert words in err, err
    damaged = tmp_path / "d" / "table1.json"  # its rows would be lost: refused before any training
    damaged.parent.mkdir()
    damaged.write_text('{"tasks": {"CBL-DrawerPull-v0": 3}}')
    rc, _, err = run_main("experiment", "table1", "--out", str(damaged.parent), "--task", TASK, "--quick")
    assert_one_line_error(rc, err)
    assert "damaged" in err and damaged.read_text() == '{"tasks": {"CBL-DrawerPull-v0": 3}}', err


@pytest.mark.experiment
def test_exploration_sweep_tiny(tmp_path):
    out = tmp_path / "x"
    args = ("experiment", "exploration", "--out", str(out), "--scales", "0.1,1", "--methods", "sac-gmm-hap",
            "--episodes", "3", "--eval-episodes", "1", "--json")
    rc, stdout, err = run_cli(*args, timeout=600)
    assert rc == 0, err
    res = json.loads(stdout)
    assert [(r["method"], r["sigma"]) for r in res["runs"]] == [("sac-gmm-hap", 0.1), ("sac-gmm-hap", 1.0)]
    for r in res["runs"]:
        assert r["episodes"] == 3
        for k in ("train_success", "train_collisions", "train_violations", "eval_success"):
            assert 0.0 <= r[k] <= 1.0
    # The wide scale holds its spread: a higher entropy target than the default's.
    assert res["runs"][1]["target_entropy"] > res["runs"][0]["target_entropy"]
    assert (out / "exploration.png").read_bytes()[:8] == PNG_SIGNATURE
    assert json.loads((out / "exploration.json").read_text())["runs"] == res["runs"]
    rc, _, err = run_cli("experiment", "exploration", "--out", str(out), "--methods", "gmm")
    assert_one_line_error(rc, err)


@pytest.mark.experiment
def test_cbl_eval_on_a_committed_policy_reproduces_its_table_row():
    """results/table1.json and results/policies/<task>-<method>.pt: `cbl eval` on the row's
    committed policy (its median seed) over the first ICs of the table's held-out stream
    gives what the table recorded for those ICs, within sampling error."""

    results = REPO / "results"
    table = json.loads((results / "table1.json").read_text())
    # The drawer's SAC-GMM-HAP row: its policy is pi-hat, the one cbl refine and cbl bridge start from.
    task, method = "CBL-DrawerPull-v0", "sac-gmm-hap"
    row = table["tasks"][task]["methods"][method]
    record = next(r for r in row["runs"] if r["seed"] == row["policy_seed"])
    k = 10
    rc, stdout, err = run_cli("eval", "--task", task, "--method", method, "--checkpoint",
                              str(results / "policies" / f"{task}-{method}.pt"), "--episodes", str(k),
                              "--seed", str(table["eval_seed"]), "--json", timeout=600)
    assert rc == 0, err
    ours = json.loads(stdout)["success_rate"]
    recorded = sum(record["success_by_ic"][:k]) / k
    # The same ICs, a deterministic policy and no observation noise: only the simulator's
    # floating point could differ; allow one IC either way, and the whole row's mean too.
    assert abs(ours - recorded) <= 1 / k + 1e-9, (ours, recorded)
    p = record["success"]
    assert abs(ours - p) <= 2.6 * max(p * (1 - p), 0.05) ** 0.5 / k ** 0.5 + 1e-9, (ours, p)
