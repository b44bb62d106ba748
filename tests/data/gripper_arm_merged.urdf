<?xml version="1.0"?>
<!-- tests/data/gripper_arm.urdf merged by hand, the fingers locked at 0.02 m (docs/urdf.md):
     link1 + camera: m = 2.2 kg, com x = 0.2 * 0.11 / 2.2 = 0.01 m; the camera's diagonal
       inertia turned 90 deg about z (ixx <-> iyy), and the parallel-axis terms
       2 (0.01)^2 and 0.2 (0.1)^2 on iyy and izz:
       ixx = 0.01 + 0.0001, iyy = 0.01 + 0.0002 + 0.0002 + 0.002, izz = 0.004 + 0.0003 + 0.0002 + 0.002;
     link3 + hand (com z 0.24) + fingers (com (0, +-0.02, 0.30)): m = 1.6 kg,
       com z = (0.1 + 0.12 + 2 * 0.015) / 1.6 = 0.15625 m; the offsets from it -0.05625, 0.08375,
       and (+-0.02, 0.14375) give
       ixx = 0.00402 + 0.0031640625 + 0.00350703125 + 2 * 0.001053203125 = 0.0127975,
       iyy = 0.00402 + 0.0031640625 + 0.00350703125 + 2 * 0.001033203125 = 0.0127575,
       izz = 0.00101 + 2 * 0.05 * 0.02^2 = 0.00105 (the fingers' y offsets; the yz terms cancel);
     the fixed base (world, base_link, base, pedestal_box) is not in the model. -->
<robot name="gripper_arm_merged">
  <link name="base_link"/>
  <link name="link1">
    <inertial><origin xyz="0.01 0 0.1"/><mass value="2.2"/><inertia ixx="0.0101" ixy="0" ixz="0" iyy="0.0124" iyz="0" izz="0.0065"/></inertial>
  </link>
  <joint name="j1" type="revolute"><parent link="base_link"/><child link="link1"/>
    <origin xyz="0 0 0.2"/><axis xyz="0 0 1"/>
    <limit lower="-2.9" upper="2.9" effort="150" velocity="3.15"/><dynamics damping="0.4"/></joint>
  <link name="link2">
    <inertial><origin xyz="0 0 0.15"/><mass value="1.5"/><inertia ixx="0.008" ixy="0" ixz="0" iyy="0.008" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="j2" type="revolute"><parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0.2"/><axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="150" velocity="3.15"/><dynamics damping="0.3"/></joint>
  <link name="link3">
    <inertial><origin xyz="0 0 0.15625"/><mass value="1.6"/><inertia ixx="0.0127975" ixy="0" ixz="0" iyy="0.0127575" iyz="0" izz="0.00105"/></inertial>
  </link>
  <joint name="j3" type="revolute"><parent link="link2"/><child link="link3"/>
    <origin xyz="0 0 0.3"/><axis xyz="0 1 0"/>
    <limit lower="-2.5" upper="2.5" effort="28" velocity="3.2"/><dynamics damping="0.2"/></joint>
  <link name="tool0"/>
  <joint name="tool0_joint" type="fixed"><parent link="link3"/><child link="tool0"/>
    <origin xyz="0 0 0.32"/></joint>
</robot>
