<?xml version="1.0"?>
<!--
  Flexiv Rizon 4, kinematics only (no meshes, no collision geometry; placeholder inertials).
  Joint origins, axes, position and velocity limits from flexivrobotics/flexiv_ros2
  flexiv_description/urdf/rizon4_joints_links.xacro (the revision with joint7 origin
  (-0.015, 0.073, 0.11); releases up to 0.9.1 list (-0.055, 0.070, 0.11) there):
  j1 (0, 0, 0.155) rpy (0, 0, -pi) z; j2 (0, 0.03, 0.21) y; j3 (0, 0.035, 0.205) z;
  j4 (-0.02, -0.03, 0.19) rpy (0, 0, -pi) y; j5 (-0.02, 0.025, 0.195) rpy (0, 0, -pi) z;
  j6 (0, 0.03, 0.19) y; j7 (-0.015, 0.073, 0.11) rpy (0, -pi/2, 0) z; flange (0, 0, 0.081) rpy (0, 0, -pi).
  Root link `base_link` is the base frame.
-->
<robot name="rizon4">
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
  <link name="link7">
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
    <origin xyz="0 0 0.155" rpy="0 0 -3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.7925" upper="2.7925" velocity="2.0944" effort="123"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0.03 0.21" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.2689" upper="2.2689" velocity="2.0944" effort="123"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0.035 0.205" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" velocity="2.4435" effort="64"/>
  </joint>
  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="-0.02 -0.03 0.19" rpy="0 0 -3.141592653589793"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.8675" upper="2.6878" velocity="2.4435" effort="64"/>
  </joint>
  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="-0.02 0.025 0.195" rpy="0 0 -3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" velocity="4.8869" effort="39"/>
  </joint>
  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0.03 0.19" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.3963" upper="4.5379" velocity="4.8869" effort="39"/>
  </joint>
  <joint name="joint7" type="revolute">
    <parent link="link6"/>
    <child link="link7"/>
    <origin xyz="-0.015 0.073 0.11" rpy="0 -1.570796326794897 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" velocity="4.8869" effort="39"/>
  </joint>
  <joint name="flange_joint" type="fixed">
    <parent link="link7"/>
    <child link="flange"/>
    <origin xyz="0 0 0.081" rpy="0 0 -3.141592653589793"/>
  </joint>
</robot>
