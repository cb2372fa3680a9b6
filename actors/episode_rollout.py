"""One episode of a refinement env under a given policy: the rollout that training,
validation, evaluation and few-shot refinement share."""
from __future__ import annotations


def run_episode(env, seed: int, act, options: dict | None = None) -> dict:
    """Roll `act(obs) -> action` out on the IC of `seed` (entries of `options` override it).
    Returns the return, the outcome flags of the last step and the transitions
    (obs, action, reward, next obs, done) with done = terminated."""
    obs, _ = env.reset(seed=seed, options=options)
    ret, done, info, transitions = 0.0, False, {}, []
    while not done:
        a = act(obs)
        nxt, r, term, trunc, info = env.step(a)
        transitions.append((obs, a, r, nxt, float(term)))
        ret += r
        obs, done = nxt, term or trunc
    return {"return": ret, "success": bool(info.get("success")), "collision": bool(info.get("collision")),
            "violation": bool(info.get("violation")), "transitions": transitions}
