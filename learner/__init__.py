"""The learner role: SAC (sac.py) and its settings per method (configs.py), replay, the
learner over a transport (learner.py), the one training core (training_loop.py: budgets,
metrics, checkpoints in cbl_core.checkpoint's format, selection). It knows no simulator; it
meets the actors only on the wire."""
