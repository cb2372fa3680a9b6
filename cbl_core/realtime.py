"""Real-time scheduling for the servo loops (the bridge's RTDE loop, `cbl ursim`'s
controller): the calling thread at a SCHED_FIFO priority where the OS allows it (root, or
CAP_SYS_NICE), and a short GIL switch interval, so a loop that sleeps between periods
wakes on time even while the process's other threads compute (refinement, ArUco).

A loop at SCHED_FIFO that never slept would starve the host; these loops sleep every
period. Where the OS refuses, the loop runs at normal priority and says so once.
"""
from __future__ import annotations

import logging
import os
import sys

log = logging.getLogger(__name__)

PRIORITY = 20            # SCHED_FIFO priority (1..99): above every normal thread, below the kernel's own
SWITCH_INTERVAL = 0.001  # s: how long another thread may hold the GIL before the loop gets it (default 5 ms)


def make_realtime(name: str) -> bool:
    """Raise the calling thread to SCHED_FIFO; True if the OS allowed it."""
    if sys.getswitchinterval() > SWITCH_INTERVAL:
        sys.setswitchinterval(SWITCH_INTERVAL)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PRIORITY))
        return True
    except (AttributeError, OSError) as e:
        log.warning("%s runs at normal priority (no SCHED_FIFO: %s); expect missed deadlines on a busy host",
                    name, e)
        return False


def freeze_heap() -> None:
    """Move every object made so far (torch, ManiSkill, SAPIEN: hundreds of thousands) to
    the collector's permanent generation. Its full passes then scan only what was made
    since, instead of pausing every thread of the process for tens of milliseconds: call it
    once the set-up is done, before a real-time loop runs."""
    import gc

    gc.collect()
    gc.freeze()
