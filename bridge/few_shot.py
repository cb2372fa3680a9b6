"""Few-shot refinement (paper section IV-C): adapt a policy to one initial condition.

It starts from the bootstrapped policy pi-hat of a checkpoint (its actor, critics and
temperature), or from an untrained policy (the GMM: a zero-mean actor), and refines it on
one fixed IC in simulation. Each refinement episode is
1. unless the latest execution succeeded: `explore` rollouts of the stochastic policy on
   the IC, into a replay of this IC only, and `updates_per_episode` SAC updates on it;
2. one rollout of the deterministic policy on the IC: the execution whose success is
   reported (on hardware, the pose batch the robot runs).
A policy that succeeded is not refined further: on the robot, a working skill is kept.
Before the first episode the deterministic policy runs once as it is (`zero_shot`).
It needs no distributed system: the bridge runs it beside the robot on its mirrored
scene, whose state arrives as the IC.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

from actors.episode_rollout import run_episode
from actors.methods import LEARNING, check_method, constraint_for, make_method_env
from actors.skill_episode import EpisodeConfig, default_config, evaluation_config, scene_dim
from actors.skills import base_skill_model
from cbl_core.errors import CBLError
from cbl_core.skill_model import SkillModel
from cbl_core.checkpoint import load_checkpoint
from learner.configs import sac_config
from learner.replay import ReplayBuffer
from learner.sac import SAC, SACConfig


@dataclass
class FewShotConfig:
    explore: int = 1  # stochastic rollouts per refinement episode (simulation only)
    updates_per_episode: int = 64  # SAC updates per refinement episode
    batch_size: int = 64  # a single IC's replay is small: sampled with replacement


class FewShotRefiner:
    """The policy to start from and the env to refine in, made once for many ICs: each
    `run` starts again from the same policy."""

    def __init__(self, task: str, checkpoint=None, method: str = "sac-gmm-hap",
                 config: FewShotConfig | None = None, seed: int = 0, episode_overrides: dict | None = None,
                 agent: dict | None = None):
        """The starting policy: `checkpoint`'s, or `agent`'s (a live run's, from
        bridge.learner_link: its method, skill model, episode and SAC settings, and networks),
        or, with neither, the untrained policy of `method`."""
        self.task, self.config, self.seed = task, config or FewShotConfig(), seed
        if checkpoint is not None:
            data = load_checkpoint(checkpoint, task=task)
            if data["method"] not in LEARNING or "sac" not in data:
                raise CBLError(f"{checkpoint} holds no policy to refine")
            agent = {k: data[k] for k in ("method", "skill_model", "episode_config", "sac_config", "sac")}
        if agent is not None:
            method = agent["method"]
            model = SkillModel.from_dict(agent["skill_model"])
            ep_cfg = EpisodeConfig.from_dict(agent["episode_config"])
            self.sac_config, self.start = SACConfig(**agent["sac_config"]), agent["sac"]
        else:
            check_method(method)
            model, ep_cfg = base_skill_model(task), default_config(task, training=True)
            self.sac_config, self.start = sac_config(method, scene_dim=scene_dim(ep_cfg)), None
        if method == "sac":
            raise CBLError("few-shot refinement refines a skill (sac-gmm methods), not plain SAC")
        self.method, self.batches = method, ep_cfg.batches
        self.episode_config = replace(evaluation_config(ep_cfg), **(episode_overrides or {}))
        self.env = make_method_env(task, method, model, self.episode_config,
                                   constraint_for(task, method, self.episode_config, evaluation=True))
        self.dims = (self.env.observation_space.shape[0], self.env.action_space.shape[0])
        self.set_start(self.start, checkpoint or "the run's agent")
        self.on_rollout = None  # called with each exploration rollout (run_episode's result)

    def set_start(self, state: dict | None, source: str = "the run's agent") -> None:
        """Start later refinements from `state` (a SAC state_dict, or its networks alone:
        the newest weights of a live run)."""
        if state is not None:
            try:
                dims = (int(state["actor"]["trunk.0.weight"].shape[1]), int(state["actor"]["mean.bias"].shape[0]))
            except (KeyError, IndexError, TypeError, AttributeError):
                dims = None
            if dims != self.dims:
                raise CBLError(f"{source}'s policy does not fit the {self.method} env of {self.task}")
        self.start = state

    def starting_agent(self) -> SAC:
        """A fresh copy of the agent refinement starts from (the learner's, or a new one)."""
        sac = SAC(*self.dims, self.sac_config, device="cpu", seed=self.seed)
        if self.start is not None:
            if "actor_opt" in self.start:
                sac.load_state_dict(self.start)
            else:
                sac.load_networks(self.start)
            sac.set_progress(0.0)  # refinement is a run of its own: the actor's full learning rate
        return sac

    def zero_shot(self, ic_seed: int) -> bool:
        """Does the starting policy succeed on the IC as it is (deterministic, no refinement)?"""
        sac = self.starting_agent()
        return run_episode(self.env, ic_seed, lambda o: sac.act(o, True))["success"]

    def run(self, ic_seed: int, episodes: int, initial_condition: dict | None = None,
            variants: list | None = None) -> dict:
        """`variants`: more ICs (full initial-condition dicts) that an execution must also
        succeed on, and that the exploration visits in turn: the bridge's mirror passes the
        scene displaced by perception's error, so that a kept skill does not hang on it."""
        t0 = time.perf_counter()
        if episodes < 1:
            raise CBLError(f"--episodes must be at least 1, got {episodes}")
        cfg, env, sac = self.config, self.env, self.starting_agent()
        options = [{"initial_condition": initial_condition} if initial_condition else None]
        options += [{"initial_condition": v} for v in variants or []]
        replay = ReplayBuffer(episodes * cfg.explore * self.batches, *self.dims, seed=self.seed)

        def execute() -> bool:
            return all(run_episode(env, ic_seed, lambda o: sac.act(o, True), options=o)["success"] for o in options)

        zero_shot = ok = execute()
        successes, rollouts = [], 0
        for _ in range(episodes):
            if not ok:
                for _ in range(cfg.explore):
                    visit, rollouts = options[rollouts % len(options)], rollouts + 1
                    rollout = run_episode(env, ic_seed, sac.act, options=visit)
                    for tr in rollout["transitions"]:
                        replay.add(*tr)
                    if self.on_rollout is not None:
                        self.on_rollout(rollout)
                for _ in range(cfg.updates_per_episode):
                    sac.update(replay.sample(cfg.batch_size))
                ok = execute()
            successes.append(ok)
        self.agent = sac  # the refined policy, for the bridge to execute
        first = next((i + 1 for i, ok in enumerate(successes) if ok), None)
        return {"task": self.task, "ic_seed": ic_seed, "episodes": episodes, "success_by_episode": successes,
                "first_success": first, "zero_shot": zero_shot, "seconds": round(time.perf_counter() - t0, 2)}

    def close(self) -> None:
        self.env.close()


def refine(task: str, checkpoint=None, ic_seed: int = 0, episodes: int = 5, method: str = "sac-gmm-hap",
           config: FewShotConfig | None = None, initial_condition: dict | None = None, seed: int = 0) -> dict:
    """Refine on the IC of `ic_seed` (entries of `initial_condition` override it, as a
    mirrored scene would) for `episodes` refinement episodes, from `checkpoint`'s policy
    or, without one, from the untrained policy of `method`."""
    refiner = FewShotRefiner(task, checkpoint, method, config, seed)
    try:
        return refiner.run(ic_seed, episodes, initial_condition)
    finally:
        refiner.close()
