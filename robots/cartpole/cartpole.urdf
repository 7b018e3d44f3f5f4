<?xml version="1.0"?>
<!-- Cart-pole: a cart on a prismatic slider (x) carrying a free pole on a continuous hinge (y).
     q_hinge = 0 is the pole upright; the default pose (robot.toml) hangs it down at pi.
     Inertias are those of uniform primitives: box cart 0.4 x 0.2 x 0.15 m, 1 kg;
     pole a 1 m rod of radius 0.02 m, 0.1 kg, centre of mass at mid-length. -->
<robot name="cartpole">
  <link name="rail">
    <visual><origin xyz="0 0 0"/><geometry><box size="6.0 0.04 0.04"/></geometry></visual>
  </link>
  <link name="cart">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0052083333" ixy="0" ixz="0" iyy="0.0152083333" iyz="0" izz="0.0166666667"/>
    </inertial>
    <visual><geometry><box size="0.4 0.2 0.15"/></geometry></visual>
    <collision><geometry><box size="0.4 0.2 0.15"/></geometry></collision>
  </link>
  <joint name="slider" type="prismatic">
    <parent link="rail"/>
    <child link="cart"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.0" upper="3.0" effort="30" velocity="20"/>
    <dynamics damping="0.1" friction="0.0"/>
  </joint>
  <link name="pole">
    <inertial>
      <origin xyz="0 0 0.5" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="0.0083433333" ixy="0" ixz="0" iyy="0.0083433333" iyz="0" izz="0.00002"/>
    </inertial>
    <visual><origin xyz="0 0 0.5"/><geometry><cylinder radius="0.02" length="1.0"/></geometry></visual>
    <collision><origin xyz="0 0 0.5"/><geometry><cylinder radius="0.02" length="1.0"/></geometry></collision>
  </link>
  <joint name="hinge" type="continuous">
    <parent link="cart"/>
    <child link="pole"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit effort="0" velocity="40"/>
    <dynamics damping="0.005" friction="0.0"/>
  </joint>
  <link name="tip">
    <visual><geometry><sphere radius="0.04"/></geometry></visual>
  </link>
  <joint name="tip_fixed" type="fixed">
    <parent link="pole"/>
    <child link="tip"/>
    <origin xyz="0 0 1.0" rpy="0 0 0"/>
  </joint>
</robot>
