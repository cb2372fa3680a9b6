"""Actors: the simulated world (the tasks, the UR5 agent and its pose-tracking
controller, the scripted demonstrator, the skill-refinement episode of each method,
evaluation, the scene probe) and the actor role (the actor process and its supervisor).

Importing this package registers the `ur5_pusher` agent and the `CBL-*-v0` tasks with
ManiSkill.
"""
import logging as _logging
import os as _os

if not _os.environ.get("CBL_VERBOSE"):
    # ManiSkill warns at import that it is not a git checkout and, on every env, that there
    # is no CUDA device: both expected here. Its logger is named "mani_skill " (sic) and
    # resets its level at import, so a filter (which survives that) keeps errors only.
    _logging.getLogger("mani_skill ").addFilter(lambda r: r.levelno >= _logging.ERROR)

from . import ur5_agent  # noqa: E402,F401  (registers the agent)
from .tasks import TASK_IDS  # noqa: E402,F401  (registers the tasks)
