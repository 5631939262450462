<?xml version="1.0"?>
<!--
  KUKA LBR iiwa 14 R820, torque-actuated, with primitive geometry only (no meshes), so that it
  loads offline and its contact queries stay cheap.

  Kinematics (joint origins and axes), link masses, centres of mass, inertias, joint damping,
  acceleration limits and rotor data are the public values that Drake's own iiwa14 description
  (drake_models/iiwa_description) uses. Link frames follow that description: each joint turns
  about the z axis of its child link frame; at q = 0 the arm stands straight up along world z,
  joints 2 and 6 turn about +y, joint 4 about -y, and iiwa_link_7 is aligned with the base.
  Link 0 -> 7 along z: 0.1575, 0.2025, 0.2045, 0.2155, 0.1845, 0.2155, 0.081; flange +0.045.

  Limits are those of the KUKA data sheet:
    position  +-170, +-120, +-170, +-120, +-170, +-120, +-175 deg
    velocity   85, 85, 100, 75, 130, 135, 135 deg/s
    effort     320, 320, 176, 176, 110, 40, 40 N m
  Collision geometry of links 0-5 is the primitive (cylinder) set of the public description;
  links 6 and 7, meshes there, are a sphere and cylinders here. Visuals reuse the collision
  primitives. The wrist links 5, 6, 7 do not collide with each other (their primitives overlap).

  Actuators carry no PD gains: the model is torque-actuated. For joint PD in the plant, call
  JointActuator.set_controller_gains() before Finalize() and drive the desired-state port.
  Reflected rotor inertia (rotor_inertia * gear_ratio^2) is 3.38 kg m^2 on joints 1-4,
  1.32 on joint 5 and 1.16 on joints 6-7.
-->
<robot xmlns:drake="http://drake.mit.edu" name="iiwa14">
  <material name="iiwa_grey">
    <color rgba="0.55 0.55 0.58 1.0"/>
  </material>
  <material name="iiwa_orange">
    <color rgba="1.0 0.42 0.04 1.0"/>
  </material>
  <material name="iiwa_dark">
    <color rgba="0.2 0.2 0.2 1.0"/>
  </material>

  <!-- ============================== links ============================== -->
  <link name="iiwa_link_0">
    <inertial>
      <origin xyz="-0.1 0 0.07" rpy="0 0 0"/>
      <mass value="5.0"/>
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.06" iyz="0" izz="0.03"/>
    </inertial>
    <visual name="base">
      <origin xyz="-0.015 0 0.07" rpy="0 0 0"/>
      <geometry><cylinder radius="0.139" length="0.17"/></geometry>
      <material name="iiwa_dark"/>
    </visual>
    <collision name="base">
      <origin xyz="-0.015 0 0.07" rpy="0 0 0"/>
      <geometry><cylinder radius="0.139" length="0.17"/></geometry>
    </collision>
  </link>

  <link name="iiwa_link_1">
    <inertial>
      <origin xyz="0 -0.03 0.12" rpy="0 0 0"/>
      <mass value="5.76"/>
      <inertia ixx="0.033" ixy="0" ixz="0" iyy="0.0333" iyz="0" izz="0.0123"/>
    </inertial>
    <visual name="body">
      <origin xyz="0 -0.014 0.14" rpy="0 0 0"/>
      <geometry><cylinder radius="0.101" length="0.29"/></geometry>
      <material name="iiwa_grey"/>
    </visual>
    <collision name="body">
      <origin xyz="0 -0.014 0.14" rpy="0 0 0"/>
      <geometry><cylinder radius="0.101" length="0.29"/></geometry>
    </collision>
  </link>

  <link name="iiwa_link_2">
    <inertial>
      <origin xyz="0.0003 0.059 0.042" rpy="0 0 0"/>
      <mass value="6.35"/>
      <inertia ixx="0.0305" ixy="0" ixz="0" iyy="0.011" iyz="0" izz="0.0304"/>
    </inertial>
    <visual name="body">
      <origin xyz="0 0.056 0.035" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.101" length="0.29"/></geometry>
      <material name="iiwa_orange"/>
    </visual>
    <collision name="body">
      <origin xyz="0 0.056 0.035" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.101" length="0.29"/></geometry>
    </collision>
  </link>

  <link name="iiwa_link_3">
    <inertial>
      <origin xyz="0 0.03 0.13" rpy="0 0 0"/>
      <mass value="3.5"/>
      <inertia ixx="0.025" ixy="0" ixz="0" iyy="0.0238" iyz="0" izz="0.0076"/>
    </inertial>
    <visual name="body">
      <origin xyz="0 0.025 0.137" rpy="0 0 0"/>
      <geometry><cylinder radius="0.092" length="0.29"/></geometry>
      <material name="iiwa_grey"/>
    </visual>
    <collision name="body">
      <origin xyz="0 0.025 0.137" rpy="0 0 0"/>
      <geometry><cylinder radius="0.092" length="0.29"/></geometry>
    </collision>
  </link>

  <link name="iiwa_link_4">
    <inertial>
      <origin xyz="0 0.067 0.034" rpy="0 0 0"/>
      <mass value="3.5"/>
      <inertia ixx="0.017" ixy="0" ixz="0" iyy="0.006" iyz="0" izz="0.0164"/>
    </inertial>
    <visual name="body">
      <origin xyz="0 0.056 0.025" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.092" length="0.25"/></geometry>
      <material name="iiwa_orange"/>
    </visual>
    <collision name="body">
      <origin xyz="0 0.056 0.025" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.092" length="0.25"/></geometry>
    </collision>
  </link>

  <link name="iiwa_link_5">
    <inertial>
      <origin xyz="0.0001 0.021 0.076" rpy="0 0 0"/>
      <mass value="3.5"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.0087" iyz="0" izz="0.00449"/>
    </inertial>
    <visual name="body">
      <origin xyz="0 0.03 0.13" rpy="-0.3 0 0"/>
      <geometry><cylinder radius="0.07" length="0.29"/></geometry>
      <material name="iiwa_grey"/>
    </visual>
    <collision name="body">
      <origin xyz="0 0.03 0.13" rpy="-0.3 0 0"/>
      <geometry><cylinder radius="0.07" length="0.29"/></geometry>
    </collision>
  </link>

  <!-- Wrist housing: joint 6 turns about z through the frame origin; joint 7 sits at +0.081 y. -->
  <link name="iiwa_link_6">
    <inertial>
      <origin xyz="0 0.0006 0.0004" rpy="0 0 0"/>
      <mass value="1.8"/>
      <inertia ixx="0.0049" ixy="0" ixz="0" iyy="0.0047" iyz="0" izz="0.0036"/>
    </inertial>
    <visual name="hub">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.07" length="0.13"/></geometry>
      <material name="iiwa_orange"/>
    </visual>
    <visual name="neck">
      <origin xyz="0 0.04 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.06" length="0.08"/></geometry>
      <material name="iiwa_orange"/>
    </visual>
    <collision name="hub">
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.07" length="0.13"/></geometry>
    </collision>
    <collision name="neck">
      <origin xyz="0 0.04 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.06" length="0.08"/></geometry>
    </collision>
  </link>

  <!-- Flange disc; the tool mounts at z = 0.045 (frame iiwa_flange). -->
  <link name="iiwa_link_7">
    <inertial>
      <origin xyz="0 0 0.02" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
    <visual name="flange">
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.045"/></geometry>
      <material name="iiwa_grey"/>
    </visual>
    <collision name="flange">
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.04"/></geometry>
    </collision>
  </link>

  <!-- The mechanical flange (tool mounting face), z along the tool axis. -->
  <frame name="iiwa_flange" link="iiwa_link_7" xyz="0 0 0.045" rpy="0 0 0"/>

  <!-- ============================== joints ============================= -->
  <joint name="iiwa_joint_1" type="revolute">
    <parent link="iiwa_link_0"/>
    <child link="iiwa_link_1"/>
    <origin xyz="0 0 0.1575" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <!-- +-170 deg, 85 deg/s -->
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="320"
           velocity="1.4835298641951802" drake:acceleration="8.57"/>
    <dynamics damping="0.5"/>
  </joint>

  <joint name="iiwa_joint_2" type="revolute">
    <parent link="iiwa_link_1"/>
    <child link="iiwa_link_2"/>
    <origin xyz="0 0 0.2025" rpy="1.5707963267948966 0 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <!-- +-120 deg, 85 deg/s -->
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" effort="320"
           velocity="1.4835298641951802" drake:acceleration="8.57"/>
    <dynamics damping="0.5"/>
  </joint>

  <joint name="iiwa_joint_3" type="revolute">
    <parent link="iiwa_link_2"/>
    <child link="iiwa_link_3"/>
    <origin xyz="0 0.2045 0" rpy="1.5707963267948966 0 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <!-- +-170 deg, 100 deg/s -->
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="176"
           velocity="1.7453292519943295" drake:acceleration="8.74"/>
    <dynamics damping="0.5"/>
  </joint>

  <joint name="iiwa_joint_4" type="revolute">
    <parent link="iiwa_link_3"/>
    <child link="iiwa_link_4"/>
    <origin xyz="0 0 0.2155" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <!-- +-120 deg, 75 deg/s -->
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" effort="176"
           velocity="1.3089969389957472" drake:acceleration="11.36"/>
    <dynamics damping="0.5"/>
  </joint>

  <joint name="iiwa_joint_5" type="revolute">
    <parent link="iiwa_link_4"/>
    <child link="iiwa_link_5"/>
    <origin xyz="0 0.1845 0" rpy="-1.5707963267948966 3.141592653589793 0"/>
    <axis xyz="0 0 1"/>
    <!-- +-170 deg, 130 deg/s -->
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="110"
           velocity="2.2689280275926285" drake:acceleration="12.23"/>
    <dynamics damping="0.5"/>
  </joint>

  <joint name="iiwa_joint_6" type="revolute">
    <parent link="iiwa_link_5"/>
    <child link="iiwa_link_6"/>
    <origin xyz="0 0 0.2155" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <!-- +-120 deg, 135 deg/s -->
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" effort="40"
           velocity="2.356194490192345" drake:acceleration="15.72"/>
    <dynamics damping="0.5"/>
  </joint>

  <joint name="iiwa_joint_7" type="revolute">
    <parent link="iiwa_link_6"/>
    <child link="iiwa_link_7"/>
    <origin xyz="0 0.081 0" rpy="-1.5707963267948966 3.141592653589793 0"/>
    <axis xyz="0 0 1"/>
    <!-- +-175 deg, 135 deg/s -->
    <limit lower="-3.0543261909900767" upper="3.0543261909900767" effort="40"
           velocity="2.356194490192345" drake:acceleration="15.72"/>
    <dynamics damping="0.5"/>
  </joint>

  <!-- ===================== actuators (torque control) ===================== -->
  <!-- Actuators are named like their joints. -->
  <transmission name="iiwa_transmission_1">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_1"/>
    <actuator name="iiwa_joint_1">
      <drake:rotor_inertia value="0.0001321"/>
      <drake:gear_ratio value="160.0"/>
    </actuator>
  </transmission>
  <transmission name="iiwa_transmission_2">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_2"/>
    <actuator name="iiwa_joint_2">
      <drake:rotor_inertia value="0.0001321"/>
      <drake:gear_ratio value="160.0"/>
    </actuator>
  </transmission>
  <transmission name="iiwa_transmission_3">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_3"/>
    <actuator name="iiwa_joint_3">
      <drake:rotor_inertia value="0.0001321"/>
      <drake:gear_ratio value="160.0"/>
    </actuator>
  </transmission>
  <transmission name="iiwa_transmission_4">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_4"/>
    <actuator name="iiwa_joint_4">
      <drake:rotor_inertia value="0.0001321"/>
      <drake:gear_ratio value="160.0"/>
    </actuator>
  </transmission>
  <transmission name="iiwa_transmission_5">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_5"/>
    <actuator name="iiwa_joint_5">
      <drake:rotor_inertia value="0.0001321"/>
      <drake:gear_ratio value="100.0"/>
    </actuator>
  </transmission>
  <transmission name="iiwa_transmission_6">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_6"/>
    <actuator name="iiwa_joint_6">
      <drake:rotor_inertia value="0.0000454"/>
      <drake:gear_ratio value="160.0"/>
    </actuator>
  </transmission>
  <transmission name="iiwa_transmission_7">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_7"/>
    <actuator name="iiwa_joint_7">
      <drake:rotor_inertia value="0.0000454"/>
      <drake:gear_ratio value="160.0"/>
    </actuator>
  </transmission>

  <!-- The wrist primitives overlap each other at most joint angles. -->
  <drake:collision_filter_group name="iiwa_wrist">
    <drake:member link="iiwa_link_5"/>
    <drake:member link="iiwa_link_6"/>
    <drake:member link="iiwa_link_7"/>
    <drake:ignored_collision_filter_group name="iiwa_wrist"/>
  </drake:collision_filter_group>
</robot>
