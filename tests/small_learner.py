"""A learner's world without a simulator, shared by the tests of the learner, delivery,
chaos and security: a small SAC, a run configuration and encoded transitions messages."""
import numpy as np

from cbl_core import wire
from cbl_core.run_config import RunConfig
from learner.learner import policy_spec
from learner.sac import SACConfig

OBS, ACT = 6, 5
CFG = SACConfig(hidden=32, batch_size=16, learning_starts=16, updates_per_transition=2.0)
RUN_CONFIG = {"task": "CBL-CubePushSimple-v0", "method": "sac-gmm", "seed": 0, "skill_model": {"k": 5},
              "episode_config": {"batch_steps": 40}, "policy_spec": policy_spec(OBS, ACT, CFG),
              "validation": {"every": 50, "episodes": 20},
              "config": RunConfig(task="CBL-CubePushSimple-v0", method="sac-gmm").to_dict()}


def transitions_message(n, version=0, seq=0, **over) -> bytes:
    """An encoded `transitions` message of n random rows from actor a0 of run t1."""
    f = dict(run="t1", actor_id="a0", stream=1, seq=seq, episode_ids=np.zeros(n, np.int64), weights_version=version,
             obs=np.random.rand(n, OBS).astype(np.float32), actions=np.random.rand(n, ACT).astype(np.float32),
             rewards=np.random.rand(n).astype(np.float32), next_obs=np.random.rand(n, OBS).astype(np.float32),
             dones=np.zeros(n, np.float32))
    f.update(over)
    return wire.encode("transitions", "a0", **f)
