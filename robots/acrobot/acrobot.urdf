<?xml version="1.0"?>
<!-- Acrobot: an underactuated double pendulum. The shoulder is passive, the elbow driven.
     Both joints are continuous about y; q = 0 points the link straight up, so the default
     pose (robot.toml) hangs it down. Each link is a 1 m rod of radius 0.03 m and 1 kg with its
     centre of mass at mid-length (Spong's acrobot parameters: l = 1, lc = 0.5, m = 1). -->
<robot name="acrobot">
  <link name="base">
    <visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual>
  </link>
  <link name="upper_arm">
    <inertial>
      <origin xyz="0 0 0.5" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0835583333" ixy="0" ixz="0" iyy="0.0835583333" iyz="0" izz="0.00045"/>
    </inertial>
    <visual><origin xyz="0 0 0.5"/><geometry><cylinder radius="0.03" length="1.0"/></geometry></visual>
    <collision><origin xyz="0 0 0.5"/><geometry><cylinder radius="0.03" length="1.0"/></geometry></collision>
  </link>
  <joint name="shoulder" type="continuous">
    <parent link="base"/>
    <child link="upper_arm"/>
    <axis xyz="0 1 0"/>
    <limit effort="0" velocity="50"/>
    <dynamics damping="0.01" friction="0.0"/>
  </joint>
  <link name="forearm">
    <inertial>
      <origin xyz="0 0 0.5" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.0835583333" ixy="0" ixz="0" iyy="0.0835583333" iyz="0" izz="0.00045"/>
    </inertial>
    <visual><origin xyz="0 0 0.5"/><geometry><cylinder radius="0.03" length="1.0"/></geometry></visual>
    <collision><origin xyz="0 0 0.5"/><geometry><cylinder radius="0.03" length="1.0"/></geometry></collision>
  </link>
  <joint name="elbow" type="continuous">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0 0 1.0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit effort="8" velocity="50"/>
    <dynamics damping="0.01" friction="0.0"/>
  </joint>
</robot>
