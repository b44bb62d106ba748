<?xml version="1.0"?>
<!-- The planar two-link arm of dobjax.plants.two_link with its NOMINAL_PARAMS: two 1 kg, 1 m
     uniform links (centres of mass at 0.5 m, I = m l^2 / 12), joint damping 0.5 N m s/rad.
     The links lie along x in the x-z plane, the joints turn about -y (q1 from the horizontal,
     q2 relative to link 1), gravity is along -z. -->
<robot name="two_link">
  <link name="base"/>
  <link name="link1">
    <inertial>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0" ixy="0" ixz="0" iyy="0.08333333333333333" iyz="0" izz="0.08333333333333333"/>
    </inertial>
  </link>
  <link name="link2">
    <inertial>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0" ixy="0" ixz="0" iyy="0.08333333333333333" iyz="0" izz="0.08333333333333333"/>
    </inertial>
  </link>
  <joint name="q1" type="continuous">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <dynamics damping="0.5"/>
  </joint>
  <joint name="q2" type="continuous">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="1 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <dynamics damping="0.5"/>
  </joint>
</robot>
