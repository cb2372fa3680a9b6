"""The learner role: SAC (sac.py) and its settings per method (configs.py), replay, the
learner over a transport (learner.py), the one training core (training_loop.py), metrics
and checkpoints. It knows no simulator; it meets the actors only on the wire."""
