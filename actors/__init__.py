"""Actors: the simulated tasks, the UR5 agent and its pose-tracking controller, the
scripted demonstrator, and (later) the episode and the actor process.

Importing this package registers the `ur5_pusher` agent and the `CBL-*-v0` tasks with
ManiSkill.
"""
from . import ur5_agent  # noqa: F401  (registers the agent)
from .tasks import TASK_IDS  # noqa: F401  (registers the tasks)
