<?xml version="1.0"?>
<!--
  SS-arm III (4-DOF), the robot of "A Novel Method for Estimating External Force: Simulation Study
  with a 4-DOF Robot Manipulator". The single source of the arm's kinematics and nominal dynamics:
  the simulator, the estimator and the impedance controller all read this file.

  Kinematics (Table 1 and the joint twists of eq. 26, read as 6-vector twists [v; w]):
    joint_1 about +z through (0, 0, 0)
    joint_2 about +x through (0, 0, l1)
    joint_3 about -y through (l2, 0, l1)
    joint_4 about -y through (l2, 0, l1 + l3)
    tool0 at (l2, 0, l1 + l3 + l4) in the zero configuration (arm pointing straight up),
  with l1..l4 = 0.319, 0.1727, 0.3005, 0.3997 m. All link frames are parallel to base_link at q = 0.

  Dynamics (Table 1 masses m1..m4 = 6.9, 4.7, 4.7, 3.3 kg; the paper gives no inertias): each link
  is a solid cylinder of uniform density along its segment, centre of mass at mid-segment.
    link_1: along +z, length l1, radius 0.060 m: Izz = m r^2/2, Ixx = Iyy = m (3 r^2 + L^2)/12
    link_2: along +x, length l2, radius 0.050 m: Ixx = m r^2/2, Iyy = Izz = m (3 r^2 + L^2)/12
    link_3: along +z, length l3, radius 0.045 m
    link_4: along +z, length l4, radius 0.040 m
  tool0 carries a 1 g wiping pad (so that no simulator invents a default mass for it).

  Limits (chosen, not in the paper): positions +-170, +-120, +-135, +-135 deg; velocities 2.0, 2.0,
  2.5, 3.0 rad/s; efforts 60, 100, 60, 30 N m (joint_2 and joint_3 each hold about 23 N m of
  gravity with links 3-4 horizontal; joint_4 about 6.5 N m with link_4 horizontal; the margin is
  for contact and acceleration).
-->
<robot name="ssarm3">
  <material name="grey"><color rgba="0.6 0.6 0.6 1.0"/></material>
  <material name="orange"><color rgba="0.9 0.5 0.1 1.0"/></material>

  <link name="base_link">
    <inertial>
      <origin xyz="0 0 -0.05" rpy="0 0 0"/>
      <mass value="10.0"/>
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.05" iyz="0" izz="0.08"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.12" length="0.1"/></geometry>
      <material name="grey"/>
    </visual>
  </link>

  <joint name="joint_1" type="revolute">
    <parent link="base_link"/>
    <child link="link_1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967060" upper="2.967060" velocity="2.0" effort="60.0"/>
  </joint>

  <link name="link_1">
    <inertial>
      <origin xyz="0 0 0.1595" rpy="0 0 0"/>
      <mass value="6.9"/>
      <inertia ixx="0.0647226" ixy="0" ixz="0" iyy="0.0647226" iyz="0" izz="0.01242"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.1595" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.319"/></geometry>
      <material name="orange"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.1595" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.319"/></geometry>
    </collision>
  </link>

  <joint name="joint_2" type="revolute">
    <parent link="link_1"/>
    <child link="link_2"/>
    <origin xyz="0 0 0.319" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-2.094395" upper="2.094395" velocity="2.0" effort="100.0"/>
  </joint>

  <link name="link_2">
    <inertial>
      <origin xyz="0.08635 0 0" rpy="0 0 0"/>
      <mass value="4.7"/>
      <inertia ixx="0.005875" ixy="0" ixz="0" iyy="0.0146191" iyz="0" izz="0.0146191"/>
    </inertial>
    <visual>
      <origin xyz="0.08635 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.05" length="0.1727"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.08635 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.05" length="0.1727"/></geometry>
    </collision>
  </link>

  <joint name="joint_3" type="revolute">
    <parent link="link_2"/>
    <child link="link_3"/>
    <origin xyz="0.1727 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.356194" upper="2.356194" velocity="2.5" effort="60.0"/>
  </joint>

  <link name="link_3">
    <inertial>
      <origin xyz="0 0 0.15025" rpy="0 0 0"/>
      <mass value="4.7"/>
      <inertia ixx="0.037747" ixy="0" ixz="0" iyy="0.037747" iyz="0" izz="0.00475875"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.15025" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.3005"/></geometry>
      <material name="orange"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.15025" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.3005"/></geometry>
    </collision>
  </link>

  <joint name="joint_4" type="revolute">
    <parent link="link_3"/>
    <child link="link_4"/>
    <origin xyz="0 0 0.3005" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.356194" upper="2.356194" velocity="3.0" effort="30.0"/>
  </joint>

  <link name="link_4">
    <inertial>
      <origin xyz="0 0 0.19985" rpy="0 0 0"/>
      <mass value="3.3"/>
      <inertia ixx="0.045254" ixy="0" ixz="0" iyy="0.045254" iyz="0" izz="0.00264"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.19985" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.3997"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.19985" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.3997"/></geometry>
    </collision>
  </link>

  <joint name="tool_joint" type="fixed">
    <parent link="link_4"/>
    <child link="tool0"/>
    <origin xyz="0 0 0.3997" rpy="0 0 0"/>
  </joint>

  <link name="tool0">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-7" ixy="0" ixz="0" iyy="1e-7" iyz="0" izz="1e-7"/>
    </inertial>
    <visual>
      <geometry><sphere radius="0.015"/></geometry>
      <material name="orange"/>
    </visual>
  </link>
</robot>
