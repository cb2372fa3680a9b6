"""Training runs on this host, from a RunConfig (cbl_core/run_config.py): `cbl train`
distributed and `--local`, and what `cbl learner` needs before it serves a run.

`make_run_config` builds what every role needs before any starts: the base skill model,
the method's episode and SAC settings under the config's `settings`, the policy's sizes,
and for the constrained methods the HAP roadmap cache. The learner serves it to the actors
as the run's `run_config`.

`train_distributed` is `cbl learner` plus `cbl actors` on loopback: the learner in a child
process (`spawn`, kept alive by LearnerKeeper) listening on `tcp/127.0.0.1:7447` by
default (so other processes on the machine can join the run), and N supervised actor
processes beside it (actors/supervisor.py) until the learner reaches its budget; then it
validates the final weights (`validate_final`). Zenoh runs in peer mode with no router.
`train_local` runs the same training core with one actor in step, in one process.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

from actors.ee_delta_env import ACT_DIM as EE_ACT_DIM, obs_dim as ee_obs_dim
from actors.envs import check_seed, check_task
from actors.methods import LEARNING, check_method, constraint_for
from actors.skill_episode import EpisodeConfig, default_config, observation_dim, scene_dim
from actors.skills import base_skill_model
from cbl_core import wire
from cbl_core.atomic import atomic_write_text
from cbl_core.errors import CBLError
from cbl_core.run_config import RunConfig
from cbl_core.waiting import wait_until
from learner.configs import sac_config
from learner.learner import policy_spec
from learner.training_loop import CHECKPOINT_EVERY

from .endpoint import DEFAULT_LISTEN, announce_endpoint, run_id_for  # noqa: F401  (run_id_for: cbl's API)
from .learner_keeper import LearnerKeeper


VALIDATION = {"every": 50, "episodes": 20}  # per validating actor (one per supervisor)
LOCAL_VALIDATION = {"every": 100, "episodes": 20}  # cbl train --local


def default_actors() -> int:
    return max(1, (os.cpu_count() or 2) - 1)


def make_run_config(config: RunConfig, progress: bool = True, checkpoint: dict | None = None,
                    sac_config_override=None, episode_config_override=None, validation: dict | None = None):
    """(run_config, sac_config) for a new run of `config`, or for one resumed from `checkpoint`:
    what every role needs, built once before any starts (the skill model, the episode and
    SAC settings of the method under `config.settings`, the policy's sizes) and the config
    itself. The overrides (a SACConfig, an EpisodeConfig) replace the derived settings, for
    probes; `config.replay_capacity` applies on a resume too."""
    from dataclasses import replace

    from learner.sac import SACConfig

    task, method = config.task, config.method
    if task is None or method is None:
        raise CBLError("a run needs --task and --method")
    check_task(task), check_method(method), check_seed(config.seed)
    if method not in LEARNING:
        raise CBLError(f"method {method} does not learn; evaluate it with cbl eval")
    constraint_for(task, method)  # builds (or finds) the roadmap once, before the actors need it
    if checkpoint is not None:
        skill_model, episode = checkpoint["skill_model"], EpisodeConfig.from_dict(checkpoint["episode_config"])
        sac_cfg = SACConfig(**checkpoint["sac_config"])
    else:
        skill_model = base_skill_model(task, progress=progress).to_dict()
        episode = episode_config_override or default_config(task, training=True, settings=config.settings)
        sac_cfg = sac_config_override or sac_config(method, config.settings, scene_dim(episode))
    if config.replay_capacity is not None:
        sac_cfg = replace(sac_cfg, replay_capacity=int(config.replay_capacity))
    if method == "sac":
        obs_dim, act_dim = ee_obs_dim(episode), EE_ACT_DIM
    else:
        act_dim = _theta_dim(skill_model)
        obs_dim = observation_dim(episode, act_dim)
    episode_config = episode.to_dict()
    cfg = {"task": task, "method": method, "seed": config.seed, "skill_model": skill_model,
           "episode_config": episode_config, "policy_spec": policy_spec(obs_dim, act_dim, sac_cfg),
           "validation": dict(validation or VALIDATION), "config": config.to_dict()}
    return cfg, sac_cfg


def resumed_config(config: RunConfig, run_dir, explicit: set = frozenset()) -> tuple:
    """(the config, the checkpoint) of a run resumed from RUN_DIR/policy.pt: its task, method,
    seed and settings are the checkpoint's (what the run is); the rest is `config`'s.
    `explicit`: the settings the user gave, of which `settings` cannot change on a resume."""
    if "settings" in explicit:
        raise CBLError("--settings does not combine with --resume: a resumed run keeps the settings it started with")
    checkpoint = resume_checkpoint(run_dir)
    kept = checkpoint.get("config") or {}
    return config.replace(task=checkpoint["task"], method=checkpoint["method"], run_dir=str(run_dir),
                          seed=int(checkpoint.get("seed", config.seed)),
                          settings=kept.get("settings", config.settings)), checkpoint


def _theta_dim(skill_model: dict) -> int:
    from cbl_core.skill_model import SkillModel

    return SkillModel.from_dict(skill_model).theta_dim()


def resume_checkpoint(run_dir) -> dict:
    from cbl_core.checkpoint import load_checkpoint

    return load_checkpoint(Path(run_dir) / "policy.pt")


# ----------------------------------------------------------------------------- cbl train --local
def train_local(config: RunConfig, progress: bool = True, log_every: int = 10, sac_config=None,
                episode_config=None, validate_every: int = LOCAL_VALIDATION["every"],
                validate_episodes: int = LOCAL_VALIDATION["episodes"], transport: str = "inprocess",
                threads: int = 1) -> dict:
    """The one training core (learner/training_loop.py) with one actor in step (Sample
    Factory's serial mode): one actor episode, then every update the rate limiter allows,
    then a broadcast, so each episode acts with the newest weights. The actor's ICs are the
    run seed's training stream; it validates every `validate_every` episodes (0: never).

    `transport`: "inprocess" (`cbl train --local`: one process, no sockets) or "zenoh" (the
    same loop with the learner and the actor on two Zenoh sessions over loopback; with the
    same seed both give the same run, which tests/cbl/test_one_core.py checks).

    `threads`: torch's intra-op threads, one as in an actor process. Torch's default (one
    per core) costs little alone, but two processes that each spin one per core fight over
    them: the SAC update ran 3x slower with 2 threads than with 1 beside two other runs
    on this 2-core host (docs/results.md)."""
    import torch

    from actors.actor_process import Actor
    from cbl_core.transport import InProcessTransport, ZenohTransport
    from cbl_core.zenoh_session import free_local_endpoint
    from learner.learner import Learner
    from learner.training_loop import run_training

    config.require_run()
    if threads < 1:
        raise CBLError(f"threads must be at least 1, got {threads}")
    if transport not in ("inprocess", "zenoh"):
        raise CBLError(f"transport must be 'inprocess' or 'zenoh', got {transport!r}")
    torch.set_num_threads(threads)
    run_config, sac_cfg = make_run_config(config, progress, sac_config_override=sac_config,
                                          episode_config_override=episode_config,
                                          validation={"every": validate_every, "episodes": validate_episodes})
    if transport == "inprocess":
        learner_link = actor_link = InProcessTransport()
    else:
        endpoint = free_local_endpoint()
        learner_link = ZenohTransport(listen=[endpoint])
        actor_link = ZenohTransport(connect=[endpoint])
    run = "local"
    learner = Learner(run, run_config, sac_cfg, learner_link, broadcast_every=None, seed=config.seed)
    actor = None
    try:
        _wait(lambda: actor_link.query(wire.key(run, "run_config"), timeout=1.0), "the learner")
        actor = Actor(run, "actor0", actor_link, config.seed, run_config, validate=validate_every > 0)

        def drive():
            actor.run_episode()
            _wait(lambda: learner.totals()["episodes"] >= actor.counts["episodes"]
                  and all(learner.received[k] >= n for k, n in actor.sent.items()), "the actor's messages")
            if learner.step(max_updates=None):
                learner.broadcast()
                _wait(lambda: actor.weights.version >= learner.version, "the weights")

        return run_training(learner, config.run_dir, drive, budget_episodes=config.episodes, progress=progress,
                            report_every=None, log_every=log_every, checkpoint_every=None)
    finally:
        if actor is not None:
            actor.close()
        learner.close()
        if actor_link is not learner_link:
            actor_link.close()


def _wait(ready, what: str, timeout: float = 30.0) -> None:
    """Until `ready()` (at once in process; over Zenoh, once the messages have arrived)."""

    if not wait_until(ready, timeout, poll_s=0.001):
        raise CBLError(f"one-process training: {what} did not arrive within {timeout:.0f} s")


# ----------------------------------------------------------------------------- cbl train
def train_distributed(config: RunConfig, progress: bool = True, *, checkpoint: dict | None = None,
                      run: str | None = None, report_every: float = 2.0, checkpoint_every: float = CHECKPOINT_EVERY,
                      sac_config=None, validation: dict | None = None) -> dict:
    """A distributed run of `config` on this host: the learner in a child process, listening
    on `config.listen` (None: DEFAULT_LISTEN, or a free port on its address when another run
    holds it), and `config.actors` supervised actors. `checkpoint`: the one a resume starts
    from (resumed_config). `sac_config` replaces the method's SAC settings (a new run only);
    `validation` ({"every", "episodes"}) the validating actor's cadence."""
    config.require_run().require_budget()
    config = config.replace(actors=config.actors or default_actors())
    run_dir = Path(config.run_dir)
    run_config, sac_cfg = make_run_config(config, progress, checkpoint,
                                          sac_config_override=None if checkpoint is not None else sac_config,
                                          validation=validation)
    run = run or run_id_for(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    log = (lambda m: print(m, file=sys.stderr)) if progress else (lambda m: None)
    # Two runs started together on one host can both find the default endpoint free, and the
    # later learner then cannot bind it: where the user named no endpoint, take a free one.
    for attempt in (1, 2):
        endpoint = announce_endpoint(run, run_dir, config.listen, progress)
        try:
            summary = _learner_and_actors(run, run_config, sac_cfg, config, endpoint, log,
                                          resume=checkpoint is not None, progress=progress,
                                          report_every=report_every, checkpoint_every=checkpoint_every)
            break
        except CBLError as e:
            if config.listen is not None or attempt == 2 or "the address is taken" not in str(e):
                raise
            log(f"{endpoint} was taken as the learner started (another run starting?): trying a free port")
    val = run_config["validation"]
    # Without a validated snapshot `cbl eval` takes the final weights already.
    if int(val["every"]) > 0 and int(val["episodes"]) > 0 and summary.get("selection") is not None:
        summary["final_validation"] = validate_final(run_dir, config.task, config.method, config.seed,
                                                     int(val["episodes"]), int(summary["episodes"]))
        if summary["final_validation"]["selected"]:
            summary["selection"] = summary["final_validation"]["selection"]
        atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2))
    return summary


def _learner_and_actors(run: str, run_config: dict, sac_cfg, config: RunConfig, listen: str, log, *,
                        resume, progress, report_every, checkpoint_every) -> dict:
    """One distributed run on `listen`: the learner's process (kept alive by LearnerKeeper)
    and the actors' supervisor, until the learner's budget; its summary."""
    from actors.supervisor import ActorSupervisor

    ctx = mp.get_context("spawn")
    run_dir, actors = Path(config.run_dir), config.actors
    learner = LearnerKeeper(ctx, _learner_entry, dict(
        run=run, run_config=run_config, sac_config=sac_cfg,
        zenoh_args={"listen": [listen]}, resume=resume, progress=progress, report_every=report_every,
        checkpoint_every=checkpoint_every, threads=max(1, (os.cpu_count() or 2) - actors),
        error_file=str(run_dir / ".learner-error")), run_dir, log)
    for stale in ("summary.json", ".learner-error"):
        (run_dir / stale).unlink(missing_ok=True)
    learner.start()
    try:
        sup = ActorSupervisor({"connect": [listen.replace("0.0.0.0", "127.0.0.1")]}, actors, run=run, id_prefix="actor",
                              base_seed=config.seed, run_dir=run_dir, supervisor_id="launcher",
                              abort=lambda: learner.poll(), spool_messages=config.spool_messages,
                              max_message_bytes=config.max_message_bytes)
        try:
            # The learner's `control` `stop` ends the supervisor too; polling restarts a dead learner.
            sup.run_until_stopped(should_stop=learner.poll, log=log)
        finally:
            sup.close()
        while not learner.poll():  # the stop came: the learner is writing its last checkpoint
            time.sleep(0.1)
    except CBLError:
        learner.stop(timeout=10)
        learner.poll()
        if learner.failure is None:
            raise
        # The learner failed first (the supervisor only saw it go): its reason is the one to give.
    finally:
        learner.stop()
    if learner.failure is not None or not (run_dir / "summary.json").exists():
        raise CBLError(f"the learner failed: {learner.failure or 'it wrote no summary'}")
    summary = json.loads((run_dir / "summary.json").read_text())
    summary["actors"] = actors
    summary.setdefault("limits", {})["spool_messages"] = config.spool_messages
    summary["learner_restarts"] = learner.restarts
    return summary


def validate_final(run_dir: Path, task: str, method: str, seed: int, episodes: int, at_episode: int) -> dict:
    """The run's final weights on its validation ICs, as the validating actor runs them.
    A distributed run's last validation comes up to a validation interval (and its 20
    episodes) before the learner stops, so without this the last stretch of learning could
    never be selected. The final weights become the selected ones when they validate at
    least as well as the best so far (a tie goes to the newer weights, as in the learner);
    policy.pt is rewritten atomically."""
    from actors.evaluation import evaluate
    from cbl_core.checkpoint import load_checkpoint, save_checkpoint

    path = Path(run_dir) / "policy.pt"
    success = evaluate(task, method, path, episodes, seed, which="final", ics="validation")["success_rate"]
    data = load_checkpoint(path, task=task, method=method)
    best = (data.get("selection") or {}).get("validation_success", -1.0) if "actor_best" in data else -1.0
    out = {"success": success, "episodes": episodes, "selected": bool(success >= best), "selection": None}
    if out["selected"]:
        data["actor_best"] = {k: v.clone() for k, v in data["sac"]["actor"].items()}
        data["selection"] = out["selection"] = {"validation_success": success, "weights_version": -1,
                                                "episode": at_episode, "validate_episodes": episodes}
        save_checkpoint(path, data)
    return out


def _learner_entry(threads: int, error_file: str, **kwargs) -> None:
    """The learner child. Its one-line reason for failing goes to `error_file`, and the
    launcher reports it (so the user sees one line, not one per process)."""
    import torch

    from learner.training_loop import run_learner

    torch.set_num_threads(threads)
    try:
        run_learner(**kwargs)
    except Exception as e:  # noqa: BLE001 - the launcher turns it into the CLI's one line
        msg = str(e) if isinstance(e, CBLError) else f"{e.__class__.__name__}: {e}"
        Path(error_file).write_text(" ".join(msg.split()))
        sys.exit(2)
    except KeyboardInterrupt:
        sys.exit(130)
