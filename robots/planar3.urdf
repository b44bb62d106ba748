<?xml version="1.0"?>
<!-- A planar three-joint arm written for dobjax: a 5 kg shoulder link of 0.5 m, a 3 kg elbow
     link of 0.4 m and a 1 kg wrist link of 0.3 m (aluminium tubes, centres of mass a little
     inboard of mid-length), with a 0.5 kg tool flange on a fixed joint at the tip of the wrist
     link (merged into it). The links lie along x in the x-z plane at q = 0, the joints turn about
     -y (q1 from the horizontal, q2 and q3 relative to the previous link), gravity along -z. -->
<robot name="planar3">
  <link name="base">
    <inertial>
      <origin xyz="0 0 -0.05"/>
      <mass value="10.0"/>
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.05" iyz="0" izz="0.05"/>
    </inertial>
  </link>
  <link name="shoulder_link">
    <inertial>
      <origin xyz="0.23 0 0"/>
      <mass value="5.0"/>
      <inertia ixx="0.006" ixy="0" ixz="0" iyy="0.105" iyz="0" izz="0.105"/>
    </inertial>
  </link>
  <link name="elbow_link">
    <inertial>
      <origin xyz="0.18 0 0"/>
      <mass value="3.0"/>
      <inertia ixx="0.0025" ixy="0" ixz="0" iyy="0.041" iyz="0" izz="0.041"/>
    </inertial>
  </link>
  <link name="wrist_link">
    <inertial>
      <origin xyz="0.14 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0005" ixy="0" ixz="0" iyy="0.0076" iyz="0" izz="0.0076"/>
    </inertial>
  </link>
  <link name="tool_flange">
    <inertial>
      <origin xyz="0.02 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0003" iyz="0" izz="0.0003"/>
    </inertial>
  </link>
  <joint name="shoulder" type="revolute">
    <parent link="base"/>
    <child link="shoulder_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3.0" upper="3.0" effort="200" velocity="3"/>
    <dynamics damping="1.0"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="shoulder_link"/>
    <child link="elbow_link"/>
    <origin xyz="0.5 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.6" upper="2.6" effort="100" velocity="4"/>
    <dynamics damping="0.6"/>
  </joint>
  <joint name="wrist" type="revolute">
    <parent link="elbow_link"/>
    <child link="wrist_link"/>
    <origin xyz="0.4 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.6" upper="2.6" effort="30" velocity="6"/>
    <dynamics damping="0.3"/>
  </joint>
  <joint name="flange" type="fixed">
    <parent link="wrist_link"/>
    <child link="tool_flange"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
  </joint>
</robot>
