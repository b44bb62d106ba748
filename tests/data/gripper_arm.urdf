<?xml version="1.0"?>
<!-- A test robot shaped like a published description: a massless `world` root, a base with a
     massless `base` frame and a welded pedestal box beside the chain (the fixed base: not in
     the model), three revolute joints, a camera welded to link1 with a rotated frame, a
     massless flange and `ee_link` beside a hand welded to link3, two fingers on prismatic joints
     (the second mimics the first), a massless `tool0` between them, and what a controller
     manager or simulator reads (transmission, gazebo, safety_controller, calibration, Coulomb
     friction). Its merge by hand is tests/data/gripper_arm_merged.urdf (the fingers locked at
     0.02 m). -->
<robot name="gripper_arm">
  <link name="world"/>
  <link name="base_link">
    <inertial><mass value="3.0"/><inertia ixx="0.02" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.03"/></inertial>
  </link>
  <link name="base"/>
  <link name="pedestal_box">
    <inertial><origin xyz="-0.1 0 0.05"/><mass value="1.0"/><inertia ixx="0.002" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.002"/></inertial>
  </link>
  <joint name="world_joint" type="fixed"><parent link="world"/><child link="base_link"/></joint>
  <joint name="base_link-base" type="fixed"><parent link="base_link"/><child link="base"/>
    <origin xyz="0 0 0" rpy="0 0 3.141592653589793"/></joint>
  <joint name="pedestal" type="fixed"><parent link="base_link"/><child link="pedestal_box"/></joint>

  <link name="link1">
    <inertial><origin xyz="0 0 0.1"/><mass value="2.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.004"/></inertial>
  </link>
  <joint name="j1" type="revolute"><parent link="base_link"/><child link="link1"/>
    <origin xyz="0 0 0.2"/><axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="150" velocity="3.15"/>
    <safety_controller soft_lower_limit="-2.8" soft_upper_limit="2.8" k_position="15" k_velocity="10"/>
    <calibration rising="0.1"/>
    <dynamics damping="0.4" friction="0.2"/></joint>
  <link name="camera">
    <inertial><mass value="0.2"/><inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="0.0003"/></inertial>
  </link>
  <joint name="camera_joint" type="fixed"><parent link="link1"/><child link="camera"/>
    <origin xyz="0.11 0 0.1" rpy="0 0 1.5707963267948966"/></joint>

  <link name="link2">
    <inertial><origin xyz="0 0 0.15"/><mass value="1.5"/><inertia ixx="0.008" ixy="0" ixz="0" iyy="0.008" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="j2" type="revolute"><parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0.2"/><axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="150" velocity="3.15"/>
    <dynamics damping="0.3" friction="0.2"/></joint>

  <link name="link3">
    <inertial><origin xyz="0 0 0.1"/><mass value="1.0"/><inertia ixx="0.003" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.0005"/></inertial>
  </link>
  <joint name="j3" type="revolute"><parent link="link2"/><child link="link3"/>
    <origin xyz="0 0 0.3"/><axis xyz="0 1 0"/>
    <limit lower="-2.5" upper="2.5" effort="28" velocity="3.2"/>
    <dynamics damping="0.2"/></joint>

  <link name="ee_link"/>
  <joint name="ee_fixed_joint" type="fixed"><parent link="link3"/><child link="ee_link"/>
    <origin xyz="0 0 0.2" rpy="0 -1.5707963267948966 0"/></joint>
  <link name="flange"/>
  <joint name="flange_joint" type="fixed"><parent link="link3"/><child link="flange"/>
    <origin xyz="0 0 0.2"/></joint>
  <link name="hand">
    <inertial><origin xyz="0 0 0.04"/><mass value="0.5"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.0005"/></inertial>
  </link>
  <joint name="hand_joint" type="fixed"><parent link="flange"/><child link="hand"/></joint>
  <link name="left_finger">
    <inertial><origin xyz="0 0 0.02"/><mass value="0.05"/><inertia ixx="1e-05" ixy="0" ixz="0" iyy="1e-05" iyz="0" izz="5e-06"/></inertial>
  </link>
  <link name="right_finger">
    <inertial><origin xyz="0 0 0.02"/><mass value="0.05"/><inertia ixx="1e-05" ixy="0" ixz="0" iyy="1e-05" iyz="0" izz="5e-06"/></inertial>
  </link>
  <joint name="finger_joint1" type="prismatic"><parent link="hand"/><child link="left_finger"/>
    <origin xyz="0 0 0.08"/><axis xyz="0 1 0"/>
    <limit lower="0" upper="0.04" effort="20" velocity="0.2"/><dynamics damping="0.1"/></joint>
  <joint name="finger_joint2" type="prismatic"><parent link="hand"/><child link="right_finger"/>
    <origin xyz="0 0 0.08"/><axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.04" effort="20" velocity="0.2"/>
    <mimic joint="finger_joint1" multiplier="1" offset="0"/><dynamics damping="0.1"/></joint>
  <link name="tool0"/>
  <joint name="tool0_joint" type="fixed"><parent link="hand"/><child link="tool0"/>
    <origin xyz="0 0 0.12"/></joint>

  <transmission name="j1_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="j1"><hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface></joint>
    <actuator name="j1_motor"><mechanicalReduction>100</mechanicalReduction></actuator>
  </transmission>
  <gazebo reference="link1"><material>Gazebo/Grey</material></gazebo>
</robot>
