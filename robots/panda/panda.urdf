<?xml version="1.0"?>
<!--
  Franka Emika Panda, 7-DoF arm without gripper, fixed base, primitive geometry only.

  Kinematics: Franka's modified-DH parameters (d1=0.333, d3=0.316, a4=0.0825,
  a5=-0.0825, d5=0.384, a7=0.088, d_flange=0.107), with the joint frames of
  franka_description's panda URDF (panda_link0..panda_link7, flange panda_link8).
  Joint limits (position, velocity, effort): Franka datasheet. No <dynamics> tags
  (damping and friction nominally zero).

  Inertial parameters of panda_link1..panda_link7: the feasible parameters identified in
    C. Gaz, M. Cognetti, A. Oliva, P. Robuffo Giordano, A. De Luca,
    "Dynamic Identification of the Franka Emika Panda Robot With Retrieval of Feasible
    Parameters Using Penalty-Based Optimization", IEEE Robotics and Automation Letters
    4(4):4147-4154, 2019, doi:10.1109/LRA.2019.2931248 (supplementary material, tables VIII and IX),
  copied without change from the authors' repository
    github.com/marcocognetti/FrankaEmikaPandaDynModel,
    file matlab/ConvertDynPars2VREP/DynPars2VREP.m (arrays m, CoM_l, Il).
  Il rows there are [Ixx Ixy Ixz Iyy Iyz Izz]: the inertia about the centre of mass, with
  axes parallel to the link (DH) frame, which is what a URDF <inertia> wants (rpy 0 0 0).
  The same numbers appear in mujoco_menagerie franka_emika_panda/panda_nohand.xml.

  Notes:
  - Link 1 centre-of-mass z: the source gives 0 (kept here). That coordinate lies
    along joint 1's axis and cannot be identified; with a fixed base it has no effect on
    the joint torques. (mujoco_menagerie uses -0.04762 instead.)
  - Link 7: the paper's model has no end effector and ends at DH frame 7. Its link-7
    parameters are used unchanged; they lump link 7 with the flange (the CoM, z = 0.0616 m,
    lies between joint 7 and the flange face at 0.107 m). So panda_link8 (the flange
    frame) has no inertial and no geometry: it is only a frame, and nothing is counted twice.
  - panda_link0 is fixed to the world; its inertial is a placeholder (link0 values
    of mujoco_menagerie) and has no effect on the arm dynamics.
  - Friction is not modelled: the paper's sigmoid friction model can't be written in URDF.
  - Geometry: cylinders, spheres and boxes roughly matching the real arm (about 0.06 m radius).
-->
<robot name="panda">
  <material name="white">
    <color rgba="0.95 0.95 0.95 1"/>
  </material>
  <material name="dark">
    <color rgba="0.25 0.25 0.25 1"/>
  </material>

  <link name="panda_link0">
    <!-- base inertial: plausible only (fixed to world, no effect on the arm dynamics);
         values of link0 in mujoco_menagerie franka_emika_panda/panda_nohand.xml -->
    <inertial>
      <origin xyz="-0.041018 -0.00014 0.049974" rpy="0 0 0"/>
      <mass value="0.629769"/>
      <inertia ixx="0.00315" ixy="8.2904e-07" ixz="0.00015" iyy="0.00388" iyz="8.2299e-06" izz="0.004285"/>
    </inertial>
    <visual>
      <origin xyz="-0.04 0 0.07" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.09" length="0.14"/>
      </geometry>
      <material name="white"/>
    </visual>
    <visual>
      <origin xyz="-0.04 0 0.01" rpy="0 0 0"/>
      <geometry>
        <box size="0.24 0.2 0.02"/>
      </geometry>
      <material name="white"/>
    </visual>
    <collision>
      <origin xyz="-0.04 0 0.07" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.09" length="0.14"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.04 0 0.01" rpy="0 0 0"/>
      <geometry>
        <box size="0.24 0.2 0.02"/>
      </geometry>
    </collision>
  </link>

  <link name="panda_link1">
    <!-- Gaz et al. 2019, link 1 -->
    <inertial>
      <origin xyz="3.875e-03 2.081e-03 0" rpy="0 0 0"/>
      <mass value="4.970684"/>
      <inertia ixx="7.0337e-01" ixy="-1.3900e-04" ixz="6.7720e-03" iyy="7.0661e-01" iyz="1.9169e-02" izz="9.1170e-03"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.093" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.2"/>
      </geometry>
      <material name="white"/>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.06"/>
      </geometry>
      <material name="white"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.093" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.2"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.06"/>
      </geometry>
    </collision>
  </link>

  <link name="panda_link2">
    <!-- Gaz et al. 2019, link 2 -->
    <inertial>
      <origin xyz="-3.141e-03 -2.872e-02 3.495e-03" rpy="0 0 0"/>
      <mass value="0.646926"/>
      <inertia ixx="7.9620e-03" ixy="-3.9250e-03" ixz="1.0254e-02" iyy="2.8110e-02" iyz="7.0400e-04" izz="2.5995e-02"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.12"/>
      </geometry>
      <material name="white"/>
    </visual>
    <visual>
      <origin xyz="0 -0.095 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.19"/>
      </geometry>
      <material name="white"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.12"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 -0.095 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.19"/>
      </geometry>
    </collision>
  </link>

  <link name="panda_link3">
    <!-- Gaz et al. 2019, link 3 -->
    <inertial>
      <origin xyz="2.7518e-02 3.9252e-02 -6.6502e-02" rpy="0 0 0"/>
      <mass value="3.228604"/>
      <inertia ixx="3.7242e-02" ixy="-4.7610e-03" ixz="-1.1396e-02" iyy="3.6155e-02" iyz="-1.2805e-02" izz="1.0830e-02"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.070" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.14"/>
      </geometry>
      <material name="white"/>
    </visual>
    <visual>
      <origin xyz="0.0825 0 -0.005" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.055" length="0.11"/>
      </geometry>
      <material name="white"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.070" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.14"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.0825 0 -0.005" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.055" length="0.11"/>
      </geometry>
    </collision>
  </link>

  <link name="panda_link4">
    <!-- Gaz et al. 2019, link 4 -->
    <inertial>
      <origin xyz="-5.317e-02 1.04419e-01 2.7454e-02" rpy="0 0 0"/>
      <mass value="3.587895"/>
      <inertia ixx="2.5853e-02" ixy="7.7960e-03" ixz="-1.3320e-03" iyy="1.9552e-02" iyz="8.6410e-03" izz="2.8323e-02"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.055" length="0.11"/>
      </geometry>
      <material name="white"/>
    </visual>
    <visual>
      <origin xyz="-0.0825 0 0" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.055" length="0.11"/>
      </geometry>
      <material name="white"/>
    </visual>
    <visual>
      <origin xyz="-0.0825 0.06 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.055" length="0.1"/>
      </geometry>
      <material name="white"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.055" length="0.11"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.0825 0 0" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.055" length="0.11"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="-0.0825 0.06 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.055" length="0.1"/>
      </geometry>
    </collision>
  </link>

  <link name="panda_link5">
    <!-- Gaz et al. 2019, link 5 -->
    <inertial>
      <origin xyz="-1.1953e-02 4.1065e-02 -3.8437e-02" rpy="0 0 0"/>
      <mass value="1.225946"/>
      <inertia ixx="3.5549e-02" ixy="-2.1170e-03" ixz="-4.0370e-03" iyy="2.9474e-02" iyz="2.2900e-04" izz="8.6270e-03"/>
    </inertial>
    <visual>
      <origin xyz="0 0.03 -0.170" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.05" length="0.16"/>
      </geometry>
      <material name="white"/>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.055" length="0.12"/>
      </geometry>
      <material name="white"/>
    </visual>
    <collision>
      <origin xyz="0 0.03 -0.170" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.05" length="0.16"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.055" length="0.12"/>
      </geometry>
    </collision>
  </link>

  <link name="panda_link6">
    <!-- Gaz et al. 2019, link 6 -->
    <inertial>
      <origin xyz="6.0149e-02 -1.4117e-02 -1.0517e-02" rpy="0 0 0"/>
      <mass value="1.666555"/>
      <inertia ixx="1.9640e-03" ixy="1.0900e-04" ixz="-1.1580e-03" iyy="4.3540e-03" iyz="3.4100e-04" izz="5.4330e-03"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.12"/>
      </geometry>
      <material name="dark"/>
    </visual>
    <visual>
      <origin xyz="0.044 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry>
        <cylinder radius="0.05" length="0.088"/>
      </geometry>
      <material name="dark"/>
    </visual>
    <visual>
      <origin xyz="0.088 0.005 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.045" length="0.08"/>
      </geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.12"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.044 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry>
        <cylinder radius="0.05" length="0.088"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="0.088 0.005 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.045" length="0.08"/>
      </geometry>
    </collision>
  </link>

  <link name="panda_link7">
    <!-- Gaz et al. 2019, link 7 (includes the flange, no end effector) -->
    <inertial>
      <origin xyz="1.0517e-02 -4.252e-03 6.1597e-02" rpy="0 0 0"/>
      <mass value="7.35522e-01"/>
      <inertia ixx="1.2516e-02" ixy="-4.2800e-04" ixz="-1.1960e-03" iyy="1.0027e-02" iyz="-7.4100e-04" izz="4.8150e-03"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0575" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.04" length="0.045"/>
      </geometry>
      <material name="dark"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.0935" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.0315" length="0.027"/>
      </geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0575" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.04" length="0.045"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0.0935" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.0315" length="0.027"/>
      </geometry>
    </collision>
  </link>

  <link name="panda_link8">
    <!-- flange frame: no inertial and no geometry on purpose (massless fixed frame);
         the flange mass is part of panda_link7 -->
  </link>

  <joint name="panda_joint1" type="revolute">
    <parent link="panda_link0"/>
    <child link="panda_link1"/>
    <origin xyz="0 0 0.333" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.1750" effort="87"/>
  </joint>

  <joint name="panda_joint2" type="revolute">
    <parent link="panda_link1"/>
    <child link="panda_link2"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.7628" upper="1.7628" velocity="2.1750" effort="87"/>
  </joint>

  <joint name="panda_joint3" type="revolute">
    <parent link="panda_link2"/>
    <child link="panda_link3"/>
    <origin xyz="0 -0.316 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.1750" effort="87"/>
  </joint>

  <joint name="panda_joint4" type="revolute">
    <parent link="panda_link3"/>
    <child link="panda_link4"/>
    <origin xyz="0.0825 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0718" upper="-0.0698" velocity="2.1750" effort="87"/>
  </joint>

  <joint name="panda_joint5" type="revolute">
    <parent link="panda_link4"/>
    <child link="panda_link5"/>
    <origin xyz="-0.0825 0.384 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.6100" effort="12"/>
  </joint>

  <joint name="panda_joint6" type="revolute">
    <parent link="panda_link5"/>
    <child link="panda_link6"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.0175" upper="3.7525" velocity="2.6100" effort="12"/>
  </joint>

  <joint name="panda_joint7" type="revolute">
    <parent link="panda_link6"/>
    <child link="panda_link7"/>
    <origin xyz="0.088 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" velocity="2.6100" effort="12"/>
  </joint>

  <joint name="panda_joint8" type="fixed">
    <parent link="panda_link7"/>
    <child link="panda_link8"/>
    <origin xyz="0 0 0.107" rpy="0 0 0"/>
  </joint>
</robot>
