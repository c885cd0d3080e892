<?xml version="1.0"?>
<!--
  AgileX Piper, kinematics only (no meshes, no gripper, no collision geometry; placeholder inertials).
  Written from the Craig (modified) DH table of agilexrobotics/piper_sdk
  piper_sdk/kinematics/piper_fk.py (the "dh_is_offset = 1" table), converted from mm to m:
  a = [0, 0, 285.03, -21.98, 0, 0] mm, alpha = [0, -pi/2, 0, pi/2, -pi/2, pi/2],
  d = [123, 0, 0, 250.75, 0, 91] mm, theta offsets = [0, -172.22, -102.78, 0, 0, 0] deg.
  Joint i origin = Rx(alpha_i) Tx(a_i) Rz(offset_i) Tz(d_i), rotation about z (rotations about one axis
  commute, so the offset folds into the origin): link i frame = DH frame i, and `flange` is DH frame 6,
  the frame the SDK reports as the end pose. Root link `base_link` is the base frame.
  FK at q = 0: flange at (56.128, 0, 213.266) mm.
  Position limits from piper_sdk / FACTS: j1 +-2.6179, j2 [0, 3.14], j3 [-2.967, 0], j4 +-1.745,
  j5 +-1.22, j6 +-2.0944 rad. Velocity limits 5 rad/s per joint, the value in AgileX's
  piper_description URDF (agilexrobotics/Piper_ros); effort 100 as there.
-->
<robot name="piper">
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
    <origin xyz="0 0 0.123" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.6179" upper="2.6179" velocity="5" effort="100"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0" rpy="1.570796326794897 -0.135786615805158 -3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="3.14" velocity="5" effort="100"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.28503 0 0" rpy="0 0 -1.793849405199772"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967" upper="0" velocity="5" effort="100"/>
  </joint>
  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="-0.02198 -0.25075 0" rpy="1.570796326794897 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.745" upper="1.745" velocity="5" effort="100"/>
  </joint>
  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0 0" rpy="-1.570796326794897 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.22" upper="1.22" velocity="5" effort="100"/>
  </joint>
  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 -0.091 0" rpy="1.570796326794897 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0944" upper="2.0944" velocity="5" effort="100"/>
  </joint>
  <joint name="flange_joint" type="fixed">
    <parent link="link6"/>
    <child link="flange"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
</robot>
