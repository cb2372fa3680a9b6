"""`cbl train --local` and `cbl eval`: one process wires an actor-side environment to the
learner's SAC. The distributed system reuses the same pieces over Zenoh.

Training: episodes on IC seeds `train_ic_seed(seed, e)`, observation noise on. The SAC
policy acts from the first episode (it starts as "change nothing" plus a little noise; no
uniformly random warm-up, which would wreck the skill). It updates
`updates_per_transition` times per transition once the replay holds `learning_starts`
transitions and a batch.
Every `log_every` episodes a row goes to `metrics.csv`, and at the end come the checkpoint
`policy.pt`, the picture `learning_curve.png` and `summary.json`.

Policy selection: SAC on this problem is not monotone (it can reach the GMM's level and
beyond, then lose it). Every `validate_every` episodes the deterministic policy runs on
`validate_episodes` validation ICs (`validation_ic_seed`, disjoint from training and
evaluation ICs), and the actor with the best validation success is kept as `actor_best`
in the checkpoint; `cbl eval` uses it. The final networks are kept too.

Evaluation: `episodes` ICs from `eval_ic_seed(seed, i)`, which never overlap training or
demonstration ICs. There is no observation noise, and the policy acts deterministically
(its mean action).
"""
from __future__ import annotations

import csv
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from actors.episode_rollout import run_episode
from actors.envs import check_seed, check_task, eval_ic_seed, train_ic_seed, validation_ic_seed
from actors.methods import LEARNING, check_method, constraint_for, make_method_env
from actors.skill_episode import EpisodeConfig, default_config
from actors.skills import base_skill_model
from cbl_core.atomic import atomic_write_text
from cbl_core.errors import CBLError
from cbl_core.skill_model import SkillModel
from learner.checkpoint import load_checkpoint, save_checkpoint
from learner.configs import sac_config as method_sac_config
from learner.replay import ReplayBuffer
from learner.sac import SAC, SACConfig

METRIC_FIELDS = ["episodes", "transitions", "updates", "success_rate", "collision_rate",
                 "violation_rate", "mean_return", "alpha", "validation_success", "seconds"]
WINDOW = 50  # episodes in the moving averages of metrics.csv


def train_local(task: str, method: str, episodes: int, seed: int, run_dir, progress: bool = True,
                log_every: int = 10, sac_config: SACConfig | None = None,
                episode_config: EpisodeConfig | None = None, validate_every: int = 100,
                validate_episodes: int = 20) -> dict:
    from tqdm import tqdm

    check_task(task), check_method(method), check_seed(seed)
    if episodes < 1:
        raise CBLError(f"--episodes must be at least 1, got {episodes}")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    model = base_skill_model(task, progress=progress)
    cfg = episode_config or default_config(task, training=True)
    constraint = constraint_for(task, method)
    env = make_method_env(task, method, model, cfg, constraint)
    sac_cfg = sac_config or method_sac_config(method)
    learning = method in LEARNING
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    sac = SAC(obs_dim, act_dim, sac_cfg, seed=seed) if learning else None
    replay = ReplayBuffer(sac_cfg.replay_capacity, obs_dim, act_dim, seed=seed) if learning else None
    history, rows = [], []
    owed = 0.0
    best = {"success": -1.0, "episode": 0, "actor": None}
    val_env = None
    if learning and validate_every:
        val_env = make_method_env(task, method, model, replace(cfg, obs_noise_std=0.0), constraint)
    last_val = float("nan")
    t0 = time.perf_counter()
    bar = tqdm(range(episodes), desc=f"train {method} {task}", unit="ep", disable=not progress)
    metrics_path = run_dir / "metrics.csv"
    with open(metrics_path, "w", newline="") as fcsv:
        writer = csv.DictWriter(fcsv, fieldnames=METRIC_FIELDS)
        writer.writeheader()
        for e in bar:
            def act(o):
                if not learning:
                    return np.zeros(act_dim, np.float32)
                return sac.act(o)

            ep = run_episode(env, train_ic_seed(seed, e), act)
            if learning:
                for tr in ep["transitions"]:
                    replay.add(*tr)
                    if len(replay) >= max(sac_cfg.batch_size, sac_cfg.learning_starts):
                        owed += sac_cfg.updates_per_transition
                        while owed >= 1.0:
                            sac.update(replay.sample(sac_cfg.batch_size))
                            owed -= 1.0
            history.append(ep)
            if val_env is not None and ((e + 1) % validate_every == 0 or e + 1 == episodes):
                vals = [run_episode(val_env, validation_ic_seed(seed, i), lambda o: sac.act(o, True))["success"]
                        for i in range(validate_episodes)]
                last_val = float(np.mean(vals))
                if last_val > best["success"]:
                    best = {"success": last_val, "episode": e + 1,
                            "actor": {k: v.detach().clone() for k, v in sac.actor.state_dict().items()}}
            recent = history[-WINDOW:]
            row = {"episodes": e + 1, "transitions": replay.inserted if learning else 0,
                   "updates": sac.updates if learning else 0,
                   "success_rate": np.mean([h["success"] for h in recent]),
                   "collision_rate": np.mean([h["collision"] for h in recent]),
                   "violation_rate": np.mean([h["violation"] for h in recent]),
                   "mean_return": np.mean([h["return"] for h in recent]),
                   "alpha": sac.alpha if learning else 0.0, "validation_success": last_val,
                   "seconds": time.perf_counter() - t0}
            bar.set_postfix(success=f"{row['success_rate']:.0%}", ret=f"{row['mean_return']:.2f}")
            if (e + 1) % log_every == 0 or e + 1 == episodes:
                writer.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in row.items()})
                fcsv.flush()
                rows.append(row)
                last_val = float("nan")  # a row shows a validation only where one ran
    env.close()
    if val_env is not None:
        val_env.close()
    payload = {"task": task, "method": method, "skill_model": model.to_dict(),
               "episode_config": cfg.to_dict(), "sac_config": sac_cfg.to_dict(),
               "counters": {"episodes": episodes, "transitions": replay.inserted if learning else 0,
                            "updates": sac.updates if learning else 0, "seconds": time.perf_counter() - t0},
               "seed": seed}
    if learning:
        payload["sac"] = sac.state_dict()
        if best["actor"] is not None:
            payload["actor_best"] = best["actor"]
            payload["selection"] = {"validation_success": best["success"], "episode": best["episode"],
                                    "validate_episodes": validate_episodes}
    save_checkpoint(run_dir / "policy.pt", payload)
    plot_learning_curve(rows, run_dir / "learning_curve.png", f"{method} on {task}")
    summary = {"task": task, "method": method, "episodes": episodes, "seed": seed,
               "final_success_rate": rows[-1]["success_rate"], **payload["counters"],
               "selection": payload.get("selection"),
               "checkpoint": str(run_dir / "policy.pt"), "metrics": str(metrics_path)}
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2))
    return summary


def plot_learning_curve(rows: list, out_file, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from cbl_core.atomic import atomic_path

    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    ep = [r["episodes"] for r in rows]
    ax.plot(ep, [r["success_rate"] for r in rows], label=f"success (moving {WINDOW} episodes)")
    ax.plot(ep, [r["collision_rate"] for r in rows], label="collision", alpha=0.7)
    ax.plot(ep, [r["violation_rate"] for r in rows], label="constraint violation", alpha=0.7)
    val = [(r["episodes"], r["validation_success"]) for r in rows if np.isfinite(r["validation_success"])]
    if val:
        ax.plot(*zip(*val), "o-", label="validation success (deterministic)", ms=3)
    ax.set_xlabel("training episodes"), ax.set_ylabel("rate"), ax.set_ylim(-0.02, 1.02)
    ax.set_title(title), ax.grid(alpha=0.3), ax.legend(loc="upper left", fontsize=8)
    with atomic_path(Path(out_file)) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)


def evaluate(task: str, method: str, checkpoint=None, episodes: int = 20, seed: int = 0,
             progress: bool = False) -> dict:
    from tqdm import tqdm

    check_task(task), check_method(method), check_seed(seed)
    if episodes < 1:
        raise CBLError(f"--episodes must be at least 1, got {episodes}")
    sac = None
    if checkpoint is not None:
        data = load_checkpoint(checkpoint, task=task, method=method)
        model = SkillModel.from_dict(data["skill_model"])
        cfg = EpisodeConfig(**data["episode_config"])
        if method in LEARNING:
            if "sac" not in data:
                raise CBLError(f"{checkpoint} holds no policy")
            s = data["sac"]
            sac = SAC(int(s["obs_dim"]), int(s["act_dim"]), SACConfig(**data["sac_config"]), device="cpu")
            sac.actor.load_state_dict(data.get("actor_best", s["actor"]))
    elif method in LEARNING:
        raise CBLError(f"method {method} needs --checkpoint (a policy.pt from cbl train)")
    else:
        model = base_skill_model(task, progress=progress)
        cfg = default_config(task)
    cfg = replace(cfg, obs_noise_std=0.0)
    env = make_method_env(task, method, model, cfg, constraint_for(task, method))
    if sac is not None and env.action_space.shape[0] != sac.act_dim:
        raise CBLError(f"checkpoint policy acts in {sac.act_dim} dims, the {method} env needs "
                       f"{env.action_space.shape[0]}")
    act_dim = env.action_space.shape[0]

    def act(o):
        return sac.act(o, deterministic=True) if sac is not None else np.zeros(act_dim, np.float32)

    results = [run_episode(env, eval_ic_seed(seed, i), act)
               for i in tqdm(range(episodes), desc=f"eval {method}", disable=not progress)]
    env.close()
    return {"task": task, "method": method, "episodes": episodes,
            "success_rate": float(np.mean([r["success"] for r in results])),
            "collision_rate": float(np.mean([r["collision"] for r in results])),
            "violation_rate": float(np.mean([r["violation"] for r in results])),
            "mean_return": float(np.mean([r["return"] for r in results]))}
