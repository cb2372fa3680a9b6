"""`cbl soak`: a long run that must keep its memory flat.

A `cbl train` of SAC-GMM on the simple push with two actors (cbl/chaos/harness.py) for
`minutes`; every SAMPLE_EVERY s it reads the resident memory (VmRSS) of the learner and
of each actor from /proc. Start is the first sample after WARMUP_S (imports, scenes and
the first updates behind them), end the last one before the run stops. The replay's
arrays are allocated up front but their pages are touched only as rows arrive, so the
learner's growth is reported beside the bytes of the rows stored meanwhile.

It passes when no process grew by more than GROWTH_MB beyond that (the replay's rows,
for the learner), and the run ended cleanly.
"""
from __future__ import annotations

import time
from pathlib import Path

from cbl.chaos.harness import TrainRun

SAMPLE_EVERY = 5.0
WARMUP_S = 30.0
GROWTH_MB = 50.0


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        return None
    return None


def soak(run_dir, minutes: float, progress: bool = True) -> dict:
    from cbl_core.zenoh_session import free_local_endpoint

    run_dir = Path(run_dir)
    seconds = minutes * 60.0
    run = TrainRun.train(run_dir, seconds, free_local_endpoint())
    samples = []  # (t, transitions, {name: rss})
    try:
        run.wait_until(lambda: run.episodes() > 0, 240, "the first episodes")
        t0 = time.monotonic()
        while run.running():
            pids = {"learner": run.learner_pid(), **run.actor_pids()}
            rss = {name: rss_mb(pid) for name, pid in pids.items() if pid is not None}
            if rss and all(v is not None for v in rss.values()):
                samples.append((time.monotonic() - t0, _transitions(run_dir), rss))
                if progress and len(samples) % 12 == 1:
                    print(f"soak: {samples[-1][0]:.0f} s, " + ", ".join(f"{k} {v:.0f} MB" for k, v in rss.items()),
                          flush=True)
            time.sleep(SAMPLE_EVERY)
    finally:
        rc = run.wait(seconds + 300)
    warm = [s for s in samples if s[0] >= WARMUP_S] or samples
    if len(warm) < 2:
        return {"passed": False, "why": f"too few memory samples ({len(samples)}); see {run.log_path}"}
    (t_a, tr_a, first), (t_b, tr_b, last) = warm[0], warm[-1]
    row_bytes = _row_bytes(run_dir)
    replay_mb = (tr_b - tr_a) * row_bytes / 2 ** 20
    procs = {}
    for name in first:
        if name in last:
            allowed = GROWTH_MB + (replay_mb if name == "learner" else 0.0)
            procs[name] = {"start_mb": round(first[name], 1), "end_mb": round(last[name], 1),
                           "growth_mb": round(last[name] - first[name], 1), "allowed_mb": round(allowed, 1),
                           "flat": last[name] - first[name] <= allowed}
    why = [f"{n} grew {p['growth_mb']} MB (allowed {p['allowed_mb']})" for n, p in procs.items() if not p["flat"]]
    if rc != 0:
        why.append(f"cbl train exited {rc}: {run.tail(2)}")
    return {"minutes": minutes, "window_s": round(t_b - t_a, 1), "transitions_in_window": tr_b - tr_a,
            "replay_mb_in_window": round(replay_mb, 1), "processes": procs, "samples": len(samples),
            "passed": not why, "why": "; ".join(why)}


def _transitions(run_dir: Path) -> int:
    try:
        lines = (run_dir / "metrics.csv").read_text().strip().splitlines()
        head = lines[0].split(",")
        return int(float(lines[-1].split(",")[head.index("transitions")])) if len(lines) > 1 else 0
    except (OSError, ValueError, IndexError):
        return 0


def _row_bytes(run_dir: Path) -> int:
    """Bytes of one replay row of this run: obs, action, reward, next obs, done (float32)."""
    from cbl.chaos.harness import METHOD, TASK
    from cbl.run.launcher import make_run_config
    from cbl_core.run_config import RunConfig

    spec = make_run_config(RunConfig(task=TASK, method=METHOD), progress=False)[0]["policy_spec"]
    return 4 * (2 * int(spec["obs_dim"]) + int(spec["act_dim"]) + 2)
