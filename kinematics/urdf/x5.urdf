<?xml version="1.0"?>
<!--
  ARX X5, kinematics only (no meshes, no gripper, no collision geometry; placeholder inertials).
  Joint origins and axes from arx_x5_sdk/urdf/x5.urdf (PyPI arx-x5-sdk 0.1.7):
  j1 (0, 0, 0.0603) z; j2 (0.02, 0, 0.0402) y; j3 (-0.264, 0, 0) rpy (-pi, 0, 0) y;
  j4 (0.245, 0, -0.056) y; j5 (0.06575, -0.001, -0.0825) z; j6 (0.02845, 0, 0.0825) rpy (-pi, 0, 0) x.
  (The SDK file writes pi as 3.1416; this file uses pi.) `flange` coincides with the joint-6 frame
  (link6). Root link `base_link` is the base frame.
  That file carries no real limits (+-10 rad, 1000 rad/s). Position limits here are those of ARX's
  X5 model description (as republished in wei-hsuan-cheng/robot_descriptions arx5_description
  xacro/X5.xacro): j1 [-2.87, 3.14], j2 [0, 3.66], j3 [0, 3.14], j4 +-1.57, j5 +-1.57, j6 +-1.57 rad;
  velocity 5 rad/s per joint as listed there.
-->
<robot name="x5">
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="link1">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="link2">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="link3">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="link4">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="link5">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="link6">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="flange"/>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0.0603" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.87" upper="3.14" velocity="5" effort="100"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.02 0 0.0402" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="3.66" velocity="5" effort="100"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="-0.264 0 0" rpy="-3.141592653589793 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="3.14" velocity="5" effort="100"/>
  </joint>
  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0.245 0 -0.056" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.57" upper="1.57" velocity="5" effort="100"/>
  </joint>
  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0.06575 -0.001 -0.0825" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.57" upper="1.57" velocity="5" effort="100"/>
  </joint>
  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0.02845 0 0.0825" rpy="-3.141592653589793 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-1.57" upper="1.57" velocity="5" effort="100"/>
  </joint>
  <joint name="flange_joint" type="fixed">
    <parent link="link6"/>
    <child link="flange"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
</robot>
