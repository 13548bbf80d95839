<?xml version="1.0"?>
<!-- Unitree Z1 arm, kinematics and collision cylinders only (stbtools design reference, section 6,
     taken from Unitree's z1_description). Metres and radians; every joint rpy is 0. URDF cylinders
     lie along their local z axis: rpy "1.5708 0 0" turns one along y, "0 1.5708 0" along x.
     The gripper is not here: stbtools adds it as boxes whose opening and finger length are
     parameters (stbtools/plan/robot.py), on the fixed frame gripper_mount. -->
<robot name="z1">
  <link name="link00">
    <collision name="base">
      <origin xyz="0 0 0.0255" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0325" length="0.051"/></geometry>
    </collision>
  </link>
  <joint name="joint1" type="revolute">
    <origin xyz="0 0 0.0585" rpy="0 0 0"/>
    <parent link="link00"/>
    <child link="link01"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.618" upper="2.618" effort="30" velocity="3.1415"/>
  </joint>
  <link name="link01"/>
  <joint name="joint2" type="revolute">
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
    <parent link="link01"/>
    <child link="link02"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="2.967" effort="60" velocity="3.1415"/>
  </joint>
  <link name="link02">
    <collision name="shoulder_motor">
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.0325" length="0.102"/></geometry>
    </collision>
    <collision name="upper_arm">
      <origin xyz="-0.1625 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.0225" length="0.235"/></geometry>
    </collision>
    <collision name="elbow_motor">
      <origin xyz="-0.35 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.0325" length="0.051"/></geometry>
    </collision>
  </link>
  <joint name="joint3" type="revolute">
    <origin xyz="-0.35 0 0" rpy="0 0 0"/>
    <parent link="link02"/>
    <child link="link03"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.880" upper="0" effort="30" velocity="3.1415"/>
  </joint>
  <link name="link03">
    <collision name="forearm">
      <origin xyz="0.123 0 0.055" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.02" length="0.116"/></geometry>
    </collision>
    <collision name="forearm_motor">
      <origin xyz="0.2205 0 0.055" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.0325" length="0.059"/></geometry>
    </collision>
  </link>
  <joint name="joint4" type="revolute">
    <origin xyz="0.218 0 0.057" rpy="0 0 0"/>
    <parent link="link03"/>
    <child link="link04"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.518" upper="1.518" effort="30" velocity="3.1415"/>
  </joint>
  <link name="link04">
    <collision name="wrist_motor">
      <origin xyz="0.072 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0325" length="0.067"/></geometry>
    </collision>
  </link>
  <joint name="joint5" type="revolute">
    <origin xyz="0.07 0 0" rpy="0 0 0"/>
    <parent link="link04"/>
    <child link="link05"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.344" upper="1.344" effort="30" velocity="3.1415"/>
  </joint>
  <link name="link05"/>
  <joint name="joint6" type="revolute">
    <origin xyz="0.0492 0 0" rpy="0 0 0"/>
    <parent link="link05"/>
    <child link="link06"/>
    <axis xyz="1 0 0"/>
    <limit lower="-2.793" upper="2.793" effort="30" velocity="3.1415"/>
  </joint>
  <link name="link06">
    <collision name="wrist_roll_motor">
      <origin xyz="0.0255 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.0325" length="0.051"/></geometry>
    </collision>
  </link>
  <joint name="gripper_mount_joint" type="fixed">
    <origin xyz="0.051 0 0" rpy="0 0 0"/>
    <parent link="link06"/>
    <child link="gripper_mount"/>
  </joint>
  <link name="gripper_mount"/>
  <joint name="jaw_pivot_joint" type="fixed">
    <origin xyz="0.049 0 0" rpy="0 0 0"/>
    <parent link="gripper_mount"/>
    <child link="jaw_pivot"/>
  </joint>
  <link name="jaw_pivot"/>
</robot>
