<?xml version="1.0"?>
<robot name="ur5_pusher">
  <link name="base_link">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="4"/><inertia ixx="0.00324" ixy="0" ixz="0" iyy="0.00324" iyz="0" izz="0.00324"/></inertial>
    <visual><origin xyz="0 0 -0.01" rpy="0 0 0"/><geometry><capsule radius="0.04" length="0.01"/></geometry><material name="base_link_mat"><color rgba="0.25 0.25 0.28 1"/></material></visual>
    <collision><origin xyz="0 0 -0.01" rpy="0 0 0"/><geometry><capsule radius="0.04" length="0.01"/></geometry></collision>
  </link>
  <link name="shoulder_link">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="3.7"/><inertia ixx="0.009472" ixy="0" ixz="0" iyy="0.009472" iyz="0" izz="0.009472"/></inertial>
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><capsule radius="0.06" length="0.04"/></geometry><material name="shoulder_link_mat"><color rgba="0.35 0.55 0.75 1"/></material></visual>
    <collision><origin xyz="0 0 0" rpy="0 0 0"/><geometry><capsule radius="0.06" length="0.04"/></geometry></collision>
  </link>
  <link name="upper_arm_link">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="8.393"/><inertia ixx="0.231332" ixy="0" ixz="0" iyy="0.231332" iyz="0" izz="0.231332"/></inertial>
    <visual><origin xyz="0 0 0.068" rpy="0 0 0"/><geometry><capsule radius="0.05" length="0.136"/></geometry><material name="upper_arm_link_mat"><color rgba="0.75 0.77 0.8 1"/></material></visual>
    <collision><origin xyz="0 0 0.068" rpy="0 0 0"/><geometry><capsule radius="0.05" length="0.136"/></geometry></collision>
    <visual><origin xyz="-0.2125 0 0.136" rpy="0 1.57079633 3.14159265"/><geometry><capsule radius="0.05" length="0.425"/></geometry><material name="upper_arm_link_mat"><color rgba="0.75 0.77 0.8 1"/></material></visual>
    <collision><origin xyz="-0.2125 0 0.136" rpy="0 1.57079633 3.14159265"/><geometry><capsule radius="0.05" length="0.425"/></geometry></collision>
  </link>
  <link name="forearm_link">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="2.275"/><inertia ixx="0.0507371" ixy="0" ixz="0" iyy="0.0507371" iyz="0" izz="0.0507371"/></inertial>
    <visual><origin xyz="0 0 0.063" rpy="0 0 0"/><geometry><capsule radius="0.05" length="0.094"/></geometry><material name="forearm_link_mat"><color rgba="0.75 0.77 0.8 1"/></material></visual>
    <collision><origin xyz="0 0 0.063" rpy="0 0 0"/><geometry><capsule radius="0.05" length="0.094"/></geometry></collision>
    <visual><origin xyz="-0.196125 0 0.016" rpy="0 1.57079633 3.14159265"/><geometry><capsule radius="0.04" length="0.39225"/></geometry><material name="forearm_link_mat"><color rgba="0.75 0.77 0.8 1"/></material></visual>
    <collision><origin xyz="-0.196125 0 0.016" rpy="0 1.57079633 3.14159265"/><geometry><capsule radius="0.04" length="0.39225"/></geometry></collision>
  </link>
  <link name="wrist_1_link">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="1.219"/><inertia ixx="0.00331873" ixy="0" ixz="0" iyy="0.00331873" iyz="0" izz="0.00331873"/></inertial>
    <visual><origin xyz="0 0 -0.0425" rpy="0 0 0"/><geometry><capsule radius="0.04" length="0.085"/></geometry><material name="wrist_1_link_mat"><color rgba="0.35 0.55 0.75 1"/></material></visual>
    <collision><origin xyz="0 0 -0.0425" rpy="0 0 0"/><geometry><capsule radius="0.04" length="0.085"/></geometry></collision>
  </link>
  <link name="wrist_2_link">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="1.219"/><inertia ixx="0.00292865" ixy="0" ixz="0" iyy="0.00292865" iyz="0" izz="0.00292865"/></inertial>
    <visual><origin xyz="0 0 -0.0375" rpy="0 0 0"/><geometry><capsule radius="0.04" length="0.075"/></geometry><material name="wrist_2_link_mat"><color rgba="0.35 0.55 0.75 1"/></material></visual>
    <collision><origin xyz="0 0 -0.0375" rpy="0 0 0"/><geometry><capsule radius="0.04" length="0.075"/></geometry></collision>
  </link>
  <link name="wrist_3_link">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.1879"/><inertia ixx="0.0001879" ixy="0" ixz="0" iyy="0.0001879" iyz="0" izz="0.0001879"/></inertial>
    <visual><origin xyz="0 0 -0.05" rpy="0 0 0"/><geometry><capsule radius="0.04" length="0.02"/></geometry><material name="wrist_3_link_mat"><color rgba="0.35 0.55 0.75 1"/></material></visual>
    <collision><origin xyz="0 0 -0.05" rpy="0 0 0"/><geometry><capsule radius="0.04" length="0.02"/></geometry></collision>
  </link>
  <link name="tool0">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.001"/><inertia ixx="1.6e-07" ixy="0" ixz="0" iyy="1.6e-07" iyz="0" izz="1.6e-07"/></inertial>
  </link>
  <link name="pusher_link">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.1"/><inertia ixx="0.000196" ixy="0" ixz="0" iyy="0.000196" iyz="0" izz="0.000196"/></inertial>
    <visual><origin xyz="0 0 0.075" rpy="0 0 0"/><geometry><capsule radius="0.015" length="0.11"/></geometry><material name="pusher_link_mat"><color rgba="0.9 0.45 0.1 1"/></material></visual>
    <collision><origin xyz="0 0 0.075" rpy="0 0 0"/><geometry><capsule radius="0.015" length="0.11"/></geometry></collision>
    <visual><origin xyz="0 0 0.13" rpy="0 1.57079633 1.57079633"/><geometry><capsule radius="0.016" length="0.024"/></geometry><material name="pusher_link_mat"><color rgba="0.9 0.45 0.1 1"/></material></visual>
    <collision><origin xyz="0 0 0.13" rpy="0 1.57079633 1.57079633"/><geometry><capsule radius="0.016" length="0.024"/></geometry></collision>
  </link>
  <link name="tcp">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="0.001"/><inertia ixx="1.6e-07" ixy="0" ixz="0" iyy="1.6e-07" iyz="0" izz="1.6e-07"/></inertial>
  </link>
  <joint name="shoulder_pan_joint" type="revolute"><parent link="base_link"/><child link="shoulder_link"/><origin xyz="0 -0 0.089159" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-6.28318531" upper="6.28318531" effort="150" velocity="3.14159265"/><dynamics damping="0" friction="0"/></joint>
  <joint name="shoulder_lift_joint" type="revolute"><parent link="shoulder_link"/><child link="upper_arm_link"/><origin xyz="0 -0 0" rpy="1.57079633 0 0"/><axis xyz="0 0 1"/><limit lower="-6.28318531" upper="6.28318531" effort="150" velocity="3.14159265"/><dynamics damping="0" friction="0"/></joint>
  <joint name="elbow_joint" type="revolute"><parent link="upper_arm_link"/><child link="forearm_link"/><origin xyz="-0.425 -0 0" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-3.14159265" upper="3.14159265" effort="150" velocity="3.14159265"/><dynamics damping="0" friction="0"/></joint>
  <joint name="wrist_1_joint" type="revolute"><parent link="forearm_link"/><child link="wrist_1_link"/><origin xyz="-0.39225 -0 0.10915" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-6.28318531" upper="6.28318531" effort="28" velocity="3.14159265"/><dynamics damping="0" friction="0"/></joint>
  <joint name="wrist_2_joint" type="revolute"><parent link="wrist_1_link"/><child link="wrist_2_link"/><origin xyz="0 -0.09465 5.79564098e-18" rpy="1.57079633 0 0"/><axis xyz="0 0 1"/><limit lower="-6.28318531" upper="6.28318531" effort="28" velocity="3.14159265"/><dynamics damping="0" friction="0"/></joint>
  <joint name="wrist_3_joint" type="revolute"><parent link="wrist_2_link"/><child link="wrist_3_link"/><origin xyz="0 0.0823 5.03942158e-18" rpy="-1.57079633 0 0"/><axis xyz="0 0 1"/><limit lower="-6.28318531" upper="6.28318531" effort="28" velocity="3.14159265"/><dynamics damping="0" friction="0"/></joint>
  <joint name="wrist_3_link-tool0_fixed_joint" type="fixed"><parent link="wrist_3_link"/><child link="tool0"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <joint name="tool0-pusher_fixed_joint" type="fixed"><parent link="tool0"/><child link="pusher_link"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <joint name="pusher-tcp_fixed_joint" type="fixed"><parent link="pusher_link"/><child link="tcp"/><origin xyz="0 0 0.13" rpy="0 0 0"/></joint>
</robot>
