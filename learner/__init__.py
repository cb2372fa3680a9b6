"""The learner role: SAC updates, replay, weight broadcast and checkpoints. It knows no
simulator; it meets the actors only on the wire. (Built by the skill-model and
distributed-system issues; empty until then.)"""
