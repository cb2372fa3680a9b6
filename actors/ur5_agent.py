"""The UR5 with a pusher rod as a ManiSkill agent (`uid="ur5_pusher"`).

The URDF is generated from the public kinematics by `cbl_core.ur5_model` and committed at
`cbl_core/assets/ur5_pusher.urdf` (a test keeps the two equal). Controllers: ManiSkill's
standard `pd_joint_pos` and `pd_joint_delta_pos`, plus `pd_ee_pose_ik`, which tracks a
target tool0 pose through the closed-form IK (see `pose_controller`).
"""
from __future__ import annotations

from copy import deepcopy
from pathlib import Path

import numpy as np
import sapien

import cbl_core
from cbl_core import ur5_kinematics as kin
from mani_skill.agents.base_agent import BaseAgent, Keyframe
from mani_skill.agents.controllers import PDJointPosControllerConfig
from mani_skill.agents.registration import register_agent
from mani_skill.utils import sapien_utils

from .pose_controller import DRIVE_DAMPING, DRIVE_STIFFNESS, PDTool0PoseIKControllerConfig
from .sapien_handles import entities

URDF_PATH = Path(cbl_core.__file__).parent / "assets" / "ur5_pusher.urdf"

# Tool pointing straight down (tool x along +x, the demonstrator's orientation), TCP at
# (0.35, 0.10, 0.27) above the front of the table: nearest IK of that pose, rounded.
REST_QPOS = np.array([3.1153, -1.9054, 1.9265, -1.5919, -1.5708, -1.597])


@register_agent()
class UR5Pusher(BaseAgent):
    uid = "ur5_pusher"
    urdf_path = str(URDF_PATH)
    urdf_config = dict()
    keyframes = dict(rest=Keyframe(qpos=REST_QPOS.copy(), pose=sapien.Pose()))
    arm_joint_names = list(kin.JOINT_NAMES)
    ee_link_name = "tcp"
    flange_link_name = "tool0"

    # Stiff position drives (gravity is compensated by ManiSkill); forces capped at the
    # UR5's rated joint torques.
    arm_stiffness = DRIVE_STIFFNESS
    arm_damping = DRIVE_DAMPING
    arm_force_limit = tuple(kin.JOINT_EFFORT_LIMIT)

    @property
    def _controller_configs(self):
        common = dict(stiffness=self.arm_stiffness, damping=self.arm_damping,
                      force_limit=self.arm_force_limit)
        pd_joint_pos = PDJointPosControllerConfig(
            self.arm_joint_names, lower=None, upper=None, normalize_action=False, **common)
        pd_joint_delta_pos = PDJointPosControllerConfig(
            self.arm_joint_names, lower=-0.1, upper=0.1, use_delta=True, **common)
        pd_ee_pose_ik = PDTool0PoseIKControllerConfig(
            self.arm_joint_names, lower=None, upper=None, normalize_action=False, **common)
        return deepcopy(dict(
            pd_joint_pos=dict(arm=pd_joint_pos),
            pd_joint_delta_pos=dict(arm=pd_joint_delta_pos),
            pd_ee_pose_ik=dict(arm=pd_ee_pose_ik),
        ))

    def _after_init(self):
        links = self.robot.get_links()
        self.tcp = sapien_utils.get_obj_by_name(links, self.ee_link_name)
        self.flange = sapien_utils.get_obj_by_name(links, self.flange_link_name)
        self.base = sapien_utils.get_obj_by_name(links, "base_link")
        # SAPIEN's URDF loader ignores <limit velocity>: apply the UR5's 180 deg/s here.
        for joint in self.robot.get_active_joints():
            i = kin.JOINT_NAMES.index(joint.name)
            for j in entities(joint):
                j.set_max_velocity(float(kin.JOINT_VELOCITY_LIMIT[i]))
