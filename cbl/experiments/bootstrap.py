"""`cbl experiment bootstrap`: does bootstrapping pay? (paper sections IV-B and IV-C)

On new ICs of one task, success against refinement episodes for
- pi-hat zero-shot (the bootstrapped policy as it is);
- few-shot refinement from pi-hat, up to `short` episodes;
- few-shot refinement from an untrained policy (the GMM), up to `short` and `long` episodes.
Two sets of ICs: `random` (the first `ics` of a stream no training or evaluation uses) and
`pi_hat_fails` (ICs of another such stream where pi-hat fails zero-shot, up to `ics` of
them, searched among at most `search` ICs). Writes DIR/bootstrap.json and DIR/bootstrap.png.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from actors.envs import check_task
from cbl_core.atomic import atomic_path, atomic_write_text
from cbl_core.errors import CBLError
from cbl_core.names import BOOTSTRAP_RANDOM_ICS, BOOTSTRAP_SEARCH_ICS

from bridge.few_shot import FewShotRefiner


def _curve(results: list, episodes: int) -> list:
    """Fraction of ICs solved after e refinement episodes, e = 0 (zero-shot) .. episodes."""
    if not results:
        return []
    ok = np.array([[r["zero_shot"]] + r["success_by_episode"][:episodes] for r in results], bool)
    return [float(v) for v in ok.mean(0)]


def bootstrap_study(task: str, checkpoint, out_dir, ics: int = 20, short: int = 5, long: int = 50,
                    search: int = 200, progress: bool = True) -> dict:
    from tqdm import tqdm

    check_task(task)
    if ics < 1 or short < 1 or long < short:
        raise CBLError("need --ics >= 1 and 1 <= short <= long refinement episodes")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    pi_hat = FewShotRefiner(task, checkpoint)
    gmm = FewShotRefiner(task, None, method=pi_hat.method)
    sets = {"random": [BOOTSTRAP_RANDOM_ICS + i for i in range(ics)], "pi_hat_fails": []}
    for i in tqdm(range(search), desc="ICs where pi-hat fails", disable=not progress):
        if len(sets["pi_hat_fails"]) >= ics:
            break
        if not pi_hat.zero_shot(BOOTSTRAP_SEARCH_ICS + i):
            sets["pi_hat_fails"].append(BOOTSTRAP_SEARCH_ICS + i)
    runs = {}
    for name, seeds in sets.items():
        for start, refiner, n in (("pi_hat", pi_hat, short), ("gmm", gmm, long)):
            runs[(name, start)] = [refiner.run(s, n)
                                   for s in tqdm(seeds, desc=f"{name}: refine from {start}", disable=not progress)]
    pi_hat.close(), gmm.close()
    out = {"task": task, "checkpoint": str(checkpoint), "short": short, "long": long,
           "ic_seeds": sets, "searched_for_failures": search, "sets": {}}
    for name in sets:
        pi, gmm = runs[(name, "pi_hat")], runs[(name, "gmm")]
        out["sets"][name] = {
            "ics": len(sets[name]),
            "pi_hat_zero_shot": _curve(pi, 0)[0] if pi else None,
            f"pi_hat_within_{short}": _curve(pi, short)[-1] if pi else None,
            f"gmm_within_{short}": _curve(gmm, short)[-1] if gmm else None,
            f"gmm_within_{long}": _curve(gmm, long)[-1] if gmm else None,
            "curve_pi_hat": _curve(pi, short), "curve_gmm": _curve(gmm, long),
            "runs": {"pi_hat": pi, "gmm": gmm}}
    atomic_write_text(out_dir / "bootstrap.json", json.dumps(out, indent=1))
    _plot(out, out_dir / "bootstrap.png")
    return out


def _plot(res: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in res["sets"] if res["sets"][n]["ics"]]
    fig, axes = plt.subplots(1, len(names), figsize=(5.2 * len(names), 3.8), dpi=110, squeeze=False)
    for ax, name in zip(axes[0], names):
        s = res["sets"][name]
        ax.plot(range(len(s["curve_pi_hat"])), s["curve_pi_hat"], "o-", label="refined from π̂ (bootstrapped)")
        ax.plot(range(len(s["curve_gmm"])), s["curve_gmm"], ".-", label="refined from the GMM (untrained)")
        ax.set_xscale("symlog", linthresh=5)
        ticks = [t for t in (0, 1, 2, 3, 4, 5, 10, 20, 50, 100) if t <= res["long"]]
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.set_xlabel("refinement episodes on the IC (0 = zero-shot)"), ax.set_ylabel("ICs solved")
        ax.set_ylim(-0.02, 1.02), ax.grid(alpha=0.3), ax.legend(fontsize=8, loc="lower right")
        ax.set_title(f"{name.replace('_', ' ')} ICs ({s['ics']})")
    fig.suptitle(f"Few-shot refinement on new ICs: {res['task']}")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)
