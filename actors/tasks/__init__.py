"""The three CBL tasks, one per file, registered with ManiSkill on import."""
from .cube_push_difficult import CubePushDifficultEnv
from .cube_push_simple import CubePushSimpleEnv
from .drawer_pull import DrawerPullEnv

TASK_IDS = ("CBL-DrawerPull-v0", "CBL-CubePushSimple-v0", "CBL-CubePushDifficult-v0")

__all__ = ["CubePushSimpleEnv", "CubePushDifficultEnv", "DrawerPullEnv", "TASK_IDS"]
