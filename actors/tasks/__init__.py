"""The CBL tasks, one per file, registered with ManiSkill on import."""
from .cube_push_difficult import CubePushDifficultEnv
from .cube_push_shelf import CubePushShelfEnv
from .cube_push_simple import CubePushSimpleEnv
from .drawer_pull import DrawerPullEnv

from cbl_core.names import TASK_IDS

__all__ = ["CubePushSimpleEnv", "CubePushDifficultEnv", "CubePushShelfEnv", "DrawerPullEnv", "TASK_IDS"]
