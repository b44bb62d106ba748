<?xml version="1.0"?>
<!-- A 7-joint arm written for dobjax, shaped like a published description package: the
     proportions and ratings of a 14 kg-class collaborative arm (0.36 m to the shoulder, 0.42 m
     upper arm, 0.40 m forearm; link masses 4, 4, 3, 2.7, 1.7, 1.8 and 0.3 kg, their inertias
     those of solid cylinders), joint frames rotated by rpy as such files do, a massless `world`
     root and a `base` frame on the base side, a cable guide welded to link_3, a flange with a
     massless `link_ee` and a two-finger gripper whose second finger mimics the first, a `tool0`
     frame at the fingertips, and the elements a simulator or a controller manager reads
     (transmission, gazebo, safety_controller, calibration, Coulomb friction). Joint axes are the
     links' z; at q = 0 the arm stands straight up. -->
<robot name="arm7">
  <link name="world"/>
  <joint name="world_joint" type="fixed">
    <parent link="world"/>
    <child link="base_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="base_link">
    <inertial>
      <origin xyz="-0.1 0 0.07" rpy="0 0 0"/>
      <mass value="5.0"/>
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.06" iyz="0" izz="0.03"/>
    </inertial>
  </link>
  <!-- the ROS-Industrial base frame: massless, on the base side of the chain -->
  <link name="base"/>
  <joint name="base_link-base" type="fixed">
    <parent link="base_link"/>
    <child link="base"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="media_flange">
    <inertial>
      <origin xyz="0 0 0.01"/>
      <mass value="0.4"/>
      <inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0004" iyz="0" izz="0.0006"/>
    </inertial>
  </link>
  <joint name="base_link-media_flange" type="fixed">
    <parent link="base_link"/>
    <child link="media_flange"/>
    <origin xyz="-0.12 0 0.05" rpy="0 1.5707963267948966 0"/>
  </joint>

  <link name="link_1">
    <inertial>
      <origin xyz="0 -0.03 0.12" rpy="0 0 0"/>
      <mass value="4.0"/>
      <inertia ixx="0.0481" ixy="0" ixz="0" iyy="0.0481" iyz="0" izz="0.0098"/>
    </inertial>
  </link>
  <joint name="joint_a1" type="revolute">
    <parent link="base_link"/>
    <child link="link_1"/>
    <origin xyz="0 0 0.1575" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.96706" upper="2.96706" effort="320" velocity="1.4835"/>
    <safety_controller soft_lower_limit="-2.93215" soft_upper_limit="2.93215" k_position="100" k_velocity="2"/>
    <calibration rising="0.0"/>
    <dynamics damping="0.5" friction="0.1"/>
  </joint>

  <link name="link_2">
    <inertial>
      <origin xyz="0 0.09 0.04" rpy="0 0 0"/>
      <mass value="4.0"/>
      <inertia ixx="0.0349" ixy="0" ixz="0" iyy="0.0098" iyz="0" izz="0.0349"/>
    </inertial>
  </link>
  <joint name="joint_a2" type="revolute">
    <parent link="link_1"/>
    <child link="link_2"/>
    <origin xyz="0 0 0.2025" rpy="1.5707963267948966 0 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0944" upper="2.0944" effort="320" velocity="1.4835"/>
    <dynamics damping="0.5" friction="0.1"/>
  </joint>

  <link name="link_3">
    <inertial>
      <origin xyz="0 0.03 0.13" rpy="0 0 0"/>
      <mass value="3.0"/>
      <inertia ixx="0.02567" ixy="0" ixz="0" iyy="0.02567" iyz="0" izz="0.006338"/>
    </inertial>
  </link>
  <joint name="joint_a3" type="revolute">
    <parent link="link_2"/>
    <child link="link_3"/>
    <origin xyz="0 0.2045 0" rpy="1.5707963267948966 0 3.141592653589793"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.96706" upper="2.96706" effort="176" velocity="1.7453"/>
    <dynamics damping="0.5" friction="0.1"/>
  </joint>
  <!-- a cable guide welded to link_3: merged into the body joint_a3 moves -->
  <link name="cable_guide">
    <inertial>
      <origin xyz="0.01 0 0.02" rpy="0.3 0 0"/>
      <mass value="0.25"/>
      <inertia ixx="0.0003" ixy="0.00002" ixz="0" iyy="0.0002" iyz="0" izz="0.00035"/>
    </inertial>
  </link>
  <joint name="link_3-cable_guide" type="fixed">
    <parent link="link_3"/>
    <child link="cable_guide"/>
    <origin xyz="0 0.07 0.15" rpy="0 0 0.5"/>
  </joint>

  <link name="link_4">
    <inertial>
      <origin xyz="0 0.067 0.034" rpy="0 0 0"/>
      <mass value="2.7"/>
      <inertia ixx="0.01649" ixy="0" ixz="0" iyy="0.00486" iyz="0" izz="0.01649"/>
    </inertial>
  </link>
  <joint name="joint_a4" type="revolute">
    <parent link="link_3"/>
    <child link="link_4"/>
    <origin xyz="0 0 0.2155" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0944" upper="2.0944" effort="176" velocity="1.309"/>
    <dynamics damping="0.5" friction="0.1"/>
  </joint>

  <link name="link_5">
    <inertial>
      <origin xyz="0 0.02 0.08" rpy="0 0 0"/>
      <mass value="1.7"/>
      <inertia ixx="0.01239" ixy="0" ixz="0" iyy="0.01239" iyz="0" izz="0.002571"/>
    </inertial>
  </link>
  <joint name="joint_a5" type="revolute">
    <parent link="link_4"/>
    <child link="link_5"/>
    <origin xyz="0 0.1845 0" rpy="-1.5707963267948966 3.141592653589793 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.96706" upper="2.96706" effort="110" velocity="2.2689"/>
    <dynamics damping="0.5" friction="0.1"/>
  </joint>

  <link name="link_6">
    <inertial>
      <origin xyz="0 0.002 0.001" rpy="0 0 0"/>
      <mass value="1.8"/>
      <inertia ixx="0.004301" ixy="0" ixz="0" iyy="0.002723" iyz="0" izz="0.004301"/>
    </inertial>
  </link>
  <joint name="joint_a6" type="revolute">
    <parent link="link_5"/>
    <child link="link_6"/>
    <origin xyz="0 0 0.2155" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0944" upper="2.0944" effort="40" velocity="2.3562"/>
    <dynamics damping="0.5" friction="0.1"/>
  </joint>

  <link name="link_7">
    <inertial>
      <origin xyz="0 0 0.02" rpy="0 0 0"/>
      <mass value="0.3"/>
      <inertia ixx="0.0002144" ixy="0" ixz="0" iyy="0.0002144" iyz="0" izz="0.0003037"/>
    </inertial>
  </link>
  <joint name="joint_a7" type="revolute">
    <parent link="link_6"/>
    <child link="link_7"/>
    <origin xyz="0 0.081 0" rpy="-1.5707963267948966 3.141592653589793 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.05433" upper="3.05433" effort="40" velocity="2.3562"/>
    <dynamics damping="0.5" friction="0.1"/>
  </joint>

  <!-- the flange frame, massless, beside the gripper -->
  <link name="link_ee"/>
  <joint name="joint_a7-ee" type="fixed">
    <parent link="link_7"/>
    <child link="link_ee"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
  </joint>

  <!-- a two-finger gripper: the hand welded to the flange, the second finger mimics the first -->
  <link name="hand">
    <inertial>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <mass value="0.73"/>
      <inertia ixx="0.0025" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.0023"/>
    </inertial>
  </link>
  <joint name="hand_joint" type="fixed">
    <parent link="link_7"/>
    <child link="hand"/>
    <origin xyz="0 0 0.045" rpy="0 0 -0.7853981633974483"/>
  </joint>
  <link name="leftfinger">
    <inertial>
      <origin xyz="0 0.01 0.02"/>
      <mass value="0.015"/>
      <inertia ixx="2.4e-06" ixy="0" ixz="0" iyy="2.4e-06" iyz="0" izz="1.2e-06"/>
    </inertial>
  </link>
  <link name="rightfinger">
    <inertial>
      <origin xyz="0 -0.01 0.02"/>
      <mass value="0.015"/>
      <inertia ixx="2.4e-06" ixy="0" ixz="0" iyy="2.4e-06" iyz="0" izz="1.2e-06"/>
    </inertial>
  </link>
  <joint name="finger_joint1" type="prismatic">
    <parent link="hand"/>
    <child link="leftfinger"/>
    <origin xyz="0 0 0.0584" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0.0" upper="0.04" effort="20" velocity="0.2"/>
    <dynamics damping="0.3"/>
  </joint>
  <joint name="finger_joint2" type="prismatic">
    <parent link="hand"/>
    <child link="rightfinger"/>
    <origin xyz="0 0 0.0584" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.0" upper="0.04" effort="20" velocity="0.2"/>
    <mimic joint="finger_joint1" multiplier="1" offset="0"/>
    <dynamics damping="0.3"/>
  </joint>
  <!-- the tool centre point between the fingertips, massless -->
  <link name="tool0"/>
  <joint name="hand-tool0" type="fixed">
    <parent link="hand"/>
    <child link="tool0"/>
    <origin xyz="0 0 0.1034" rpy="0 0 0"/>
  </joint>

  <transmission name="trans_a1">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="joint_a1"><hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface></joint>
    <actuator name="motor_a1"><mechanicalReduction>160</mechanicalReduction></actuator>
  </transmission>
  <transmission name="trans_a2">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="joint_a2"><hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface></joint>
    <actuator name="motor_a2"><mechanicalReduction>160</mechanicalReduction></actuator>
  </transmission>
  <transmission name="trans_fingers">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="finger_joint1"><hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface></joint>
    <actuator name="motor_fingers"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <gazebo reference="link_1"><material>Gazebo/Orange</material></gazebo>
  <gazebo><plugin name="gazebo_ros_control" filename="libgazebo_ros_control.so"/></gazebo>
</robot>
