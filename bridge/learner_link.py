"""The bridge on a live run's Zenoh network: an actor like the others (`cbl bridge --connect`).

- It finds the run by its learner's liveliness token and takes the run's configuration, as
  `cbl actors` does (actors.supervisor.fetch_run_config), and refuses a run of another
  task or method.
- Before each refinement it asks `cbl/<run>/agent/latest` for the learner's newest agent:
  actor, critics and temperature (the few-shot routine needs all three; the actors'
  `weights` broadcast carries the actor alone).
- It publishes the refinement's exploration rollouts in the mirror as `transitions` on
  `cbl/<run>/transitions/<bridge id>`, and its counts as `actor_stats`, and holds the
  liveliness token `cbl/<run>/alive/actor/<bridge id>`: the learner treats it as an actor.
  Its transitions are numbered and spooled until acknowledged, as an actor's
  (cbl_core.delivery).
Everything it receives is decoded by cbl_core.wire (msgpack and raw arrays, never pickle);
a bad reply is counted and dropped. docs/wire-protocol.md lists the keys and messages.
"""
from __future__ import annotations

import os
import socket
import time

import numpy as np

from cbl_core import wire
from cbl_core.delivery import SPOOL_MESSAGES, TransitionSender
from cbl_core.errors import CBLError


class LearnerLink:
    def __init__(self, endpoint: str | None, task: str, method: str, bridge_id: str | None = None,
                 wait: float = 60.0, zenoh_config: str | None = None, spool_messages: int = SPOOL_MESSAGES,
                 max_message_bytes: int | None = None):
        """`endpoint`: the learner's (or router's); `zenoh_config`: a Zenoh profile, e.g. the
        bridge's of a secured run (cbl certs), whose endpoints `endpoint` overrides. The
        bounds of its spool and of the messages it decodes are an actor's (docs/reliability.md)."""
        from actors.supervisor import fetch_run_config
        from cbl_core.transport import ZenohTransport

        self.transport = ZenohTransport(connect=[endpoint] if endpoint else None, config_file=zenoh_config)
        try:
            self.run, self.run_config = fetch_run_config(self.transport.session, None, wait)
        except BaseException:
            self.transport.close()
            raise
        if (self.run_config["task"], self.run_config["method"]) != (task, method):
            self.transport.close()
            raise CBLError(f"the run at {endpoint or zenoh_config} trains {self.run_config['method']} on {self.run_config['task']}, "
                           f"not {method} on {task}")
        self.bridge_id = bridge_id or _profile_bridge_id(zenoh_config) or f"{socket.gethostname()}-{os.getpid()}-bridge"
        self.rejects = wire.RejectCounter(max_bytes=max_message_bytes)
        t = self.transport
        t.token(wire.key(self.run, "alive", "actor", self.bridge_id))
        self.transitions = TransitionSender(t, self.run, self.bridge_id, self.rejects, spool_messages)
        self._put_stats = t.publisher(wire.key(self.run, "stats", "actor", self.bridge_id), reliable=False)
        self.version = -1  # of the agent the refinement starts from
        self.agents_received = 0
        self.episodes = 0
        self.counts = dict.fromkeys(wire.EPISODE_COUNTS, 0)
        self.sent = 0
        self._t0 = time.perf_counter()

    def newest_agent(self, timeout: float = 10.0) -> dict:
        """The learner's newest agent as FewShotRefiner takes it: method, skill model,
        episode and SAC settings, and the networks (a state_dict without optimisers)."""
        from learner.sac import SAC, SACConfig

        for payload in self.transport.query(wire.key(self.run, "agent", "latest"), timeout=timeout):
            m = self.rejects.decode(payload, "agent", "learner", run=self.run)
            if m is None:
                continue
            try:  # an agent that does not load into this run's networks is dropped, not raised
                state = {**SAC.state_from_networks(m["tensors"]), "updates": m["updates"]}
                spec = self.run_config["policy_spec"]
                ref = SAC(int(spec["obs_dim"]), int(spec["act_dim"]), SACConfig(**m["sac_config"]), device="cpu")
                want = {k: tuple(np.shape(v)) for k, v in ref.networks().items()}
                if {k: tuple(v.shape) for k, v in m["tensors"].items()} != want:
                    raise ValueError("tensor names or shapes")  # load_state_dict would broadcast some
                ref.load_networks(state)
            except (KeyError, ValueError, TypeError, RuntimeError):
                self.rejects.reject("learner", "agent", "not the networks of this run's agent")
                continue
            self.version = m["version"]
            self.agents_received += 1
            rc = self.run_config
            return {"method": rc["method"], "skill_model": rc["skill_model"], "episode_config": rc["episode_config"],
                    "sac_config": m["sac_config"], "sac": state, "version": m["version"], "updates": m["updates"]}
        raise CBLError(f"the learner of run {self.run} sent no agent within {timeout:.0f} s")

    def publish_rollout(self, rollout: dict) -> None:
        """One exploration rollout of the refinement (actors.episode_rollout.run_episode's
        result): its transitions, then the bridge's counts."""
        transitions = rollout["transitions"]
        if not transitions:
            return
        obs, act, rew, nxt, done = (np.asarray(col, np.float32) for col in zip(*transitions))
        self.transitions.send(lambda stream, seq: wire.encode(
            "transitions", self.bridge_id, run=self.run, actor_id=self.bridge_id, stream=stream, seq=seq,
            episode_ids=np.full(len(rew), self.episodes, np.int64), weights_version=self.version,
            obs=obs, actions=act, rewards=rew, next_obs=nxt, dones=done))
        self.sent += len(rew)
        self.episodes += 1
        from actors.episode_rollout import count_episode  # (importing actors loads ManiSkill)

        count_episode(self.counts, rollout)
        self.counts["steps"] += len(rew) * int(self.run_config["episode_config"].get("batch_steps", 1))
        self._put_stats(wire.encode(
            "actor_stats", self.bridge_id, run=self.run, actor_id=self.bridge_id,
            steps_per_s=self.counts["steps"] / max(1e-9, time.perf_counter() - self._t0),
            paced_s=0.0,  # the robot's episodes never wait for the learner
            weights_version=self.version, weights_received=self.agents_received,
            weights_latency_s=0.0, **self.counts))

    def close(self) -> None:
        self.transport.close()


def _profile_bridge_id(zenoh_config) -> str | None:
    """The bridge id a per-bridge profile's certificate names (cbl certs --bridges M: bridge<j>),
    the only one the secured router lets it speak as; None for a shared certificate."""
    from cbl_core.identity import profile_identity

    found = profile_identity(zenoh_config)
    if found is not None and found[0] != "bridge":
        raise CBLError(f"{zenoh_config} is the {found[0]} {found[1]}'s profile, not a bridge's")
    return None if found is None else found[1]
