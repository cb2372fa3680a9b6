"""`cbl chaos --case corrupt-files`: a truncated and a garbage copy of each file the
system reads (a checkpoint, a demonstration file, a roadmap, a Zenoh config, camera
intrinsics), each given to the command that reads it. Each must end with one line on
stderr and a non-zero exit, leave the bad file as it was, and leave an output that
existed before untouched (no partial file over a good one)."""
from __future__ import annotations

import hashlib
import subprocess
from pathlib import Path

import numpy as np

from cbl.chaos.harness import cbl_command


def _sha(p: Path) -> str | None:
    return hashlib.sha256(p.read_bytes()).hexdigest() if p.exists() else None


def _variants(good: Path, out: Path) -> list:
    data = good.read_bytes() if good is not None and good.exists() else b"{}"
    rng = np.random.default_rng(0)
    (out / "truncated").mkdir(parents=True, exist_ok=True)
    (out / "garbage").mkdir(parents=True, exist_ok=True)
    t, g = out / "truncated" / good.name, out / "garbage" / good.name
    t.write_bytes(data[:len(data) // 2])
    g.write_bytes(rng.bytes(max(64, min(len(data), 4096))))
    return [("truncated", t), ("garbage", g)]


def case_corrupt_files(run_dir: Path, quick: bool) -> dict:
    from actors.skills import demos_dir
    from bridge.aruco_files import save_intrinsics
    from hap.build import default_cache_dir
    from cbl_core.checkpoint import committed_policy

    repo = Path(__file__).resolve().parents[2]
    task = "CBL-CubePushSimple-v0"
    img = run_dir / "blank.png"
    import cv2

    cv2.imwrite(str(img), np.full((480, 640), 255, np.uint8))
    intrinsics = run_dir / "K.yaml"
    save_intrinsics(intrinsics, np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]]), np.zeros(5), (640, 480))
    roadmaps = sorted(default_cache_dir().glob("*.npz"))
    files = {
        "checkpoint": (committed_policy(task, "sac-gmm"),
                       lambda f, o: ["eval", "--task", task, "--method", "sac-gmm", "--checkpoint", str(f),
                                     "--episodes", "1", "--json"]),
        "checkpoint to resume": (committed_policy(task, "sac-gmm"), None),
        "demonstrations": (demos_dir(task) / "trajectory.h5",
                           lambda f, o: ["replay", "--traj", str(f), "--out", str(o)]),
        "roadmap": (roadmaps[0] if roadmaps else Path("roadmap.npz"), lambda f, o: ["hap", "plot", str(f), "--out", str(o)]),
        "zenoh config": (repo / "deploy" / "zenoh" / "status.json5",
                         lambda f, o: ["status", "--zenoh-config", str(f), "--timeout", "1"]),
        "intrinsics": (intrinsics,
                       lambda f, o: ["aruco", "detect", "--image", str(img), "--intrinsics", str(f),
                                     "--marker-length", "0.05", "--dict", "DICT_4X4_50", "--json"]),
    }
    rows = []
    for name, (good, args) in files.items():
        for variant, bad in _variants(good, run_dir / name.replace(" ", "-")):
            out = bad.parent / ("out.gif" if name == "demonstrations" else "out.png")
            if name == "demonstrations":  # the good JSON beside the bad .h5: the .h5 is what is tested
                (bad.parent / "trajectory.json").write_bytes((good.parent / "trajectory.json").read_bytes())
            out.write_bytes(b"a good output from before")
            if args is None:  # cbl train --resume DIR: DIR/policy.pt is the bad one
                resume = bad.parent / "run"
                resume.mkdir(exist_ok=True)
                bad = resume / "policy.pt"
                bad.write_bytes((bad.parent.parent / good.name).read_bytes())
                cmd = ["train", "--resume", str(resume), "--budget-seconds", "5"]
            else:
                cmd = args(bad, out)
            before, out_before = _sha(bad), _sha(out)
            p = subprocess.run(cbl_command() + cmd, capture_output=True, text=True, timeout=300)
            lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
            ok = (p.returncode != 0 and len(lines) == 1 and lines[0].startswith("cbl")
                  and _sha(bad) == before and _sha(out) == out_before)
            rows.append({"file": name, "variant": variant, "exit": p.returncode, "error": lines[-1] if lines else "",
                         "one_line": len(lines) == 1, "untouched": _sha(bad) == before and _sha(out) == out_before,
                         "passed": ok})
    bad = [f"{r['file']} ({r['variant']})" for r in rows if not r["passed"]]
    return {"files": len(rows), "passed": not bad, "why": f"failed: {', '.join(bad)}" if bad else "",
            "per_file": rows}
