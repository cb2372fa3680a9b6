"""One episode of a refinement env under a given policy: the rollout that training (the
actor), validation, evaluation and few-shot refinement share."""
from __future__ import annotations


def run_episode(env, seed: int, act, options: dict | None = None, on_step=None, stop=None) -> dict:
    """Roll `act(obs) -> action` out on the IC of `seed` (entries of `options` override it).
    `on_step(obs, action, reward, next_obs, done, info)` sees every step as it happens;
    `stop()`, where given, ends the episode early when it turns true.
    Returns the return, the outcome flags of the last step and the transitions
    (obs, action, reward, next obs, done) with done = terminated."""
    obs, _ = env.reset(seed=seed, options=options)
    ret, done, info, transitions = 0.0, False, {}, []
    while not done and not (stop is not None and stop()):
        a = act(obs)
        nxt, r, term, trunc, info = env.step(a)
        transitions.append((obs, a, r, nxt, float(term)))
        if on_step is not None:
            on_step(obs, a, r, nxt, float(term), info)
        ret += r
        obs, done = nxt, term or trunc
    return {"return": ret, "success": bool(info.get("success")), "collision": bool(info.get("collision")),
            "violation": bool(info.get("violation")), "transitions": transitions}
