<?xml version="1.0"?>
<!-- A 3-joint arm (waist yaw, shoulder pitch, elbow pitch, and a tool on a fixed joint), the
     URDF example shipped with ncptc-jax (`ncptc init three_link`, or
     `arm.model = "three_link"`). Loaded through MuJoCo's URDF compiler (models/urdf.py): the
     root link is welded to the world, the fixed tool joint is merged into the forearm, the
     joint limits (position, effort, velocity) are read by `ncptc init`. Masses and inertias
     are those of aluminium links with motors, estimated by hand; no robot is modelled.
     Written by hand for ncptc-jax; no download. -->
<robot name="three_link">
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.05"/>
      <mass value="4.0"/>
      <inertia ixx="0.02" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.015"/>
    </inertial>
    <visual>
      <geometry><cylinder radius="0.08" length="0.15"/></geometry>
    </visual>
    <collision>
      <geometry><cylinder radius="0.08" length="0.15"/></geometry>
    </collision>
  </link>

  <link name="turret">
    <inertial>
      <origin xyz="0.005 0.0 0.05"/>
      <mass value="2.0"/>
      <inertia ixx="0.006" ixy="0.0002" ixz="-0.0004" iyy="0.007" iyz="0.0001" izz="0.004"/>
    </inertial>
    <collision>
      <origin xyz="0 0 0.05"/>
      <geometry><cylinder radius="0.06" length="0.1"/></geometry>
    </collision>
  </link>

  <link name="upper_arm">
    <inertial>
      <origin xyz="0.15 0.0 0.01" rpy="0.0 0.05 0.0"/>
      <mass value="1.8"/>
      <inertia ixx="0.0025" ixy="0" ixz="0.0003" iyy="0.016" iyz="0" izz="0.0155"/>
    </inertial>
    <collision>
      <origin xyz="0.15 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.04" length="0.3"/></geometry>
    </collision>
  </link>

  <link name="forearm">
    <inertial>
      <origin xyz="0.12 0.0 0.0"/>
      <mass value="0.9"/>
      <inertia ixx="0.0008" ixy="0" ixz="0" iyy="0.0055" iyz="0" izz="0.0052"/>
    </inertial>
    <collision>
      <origin xyz="0.125 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.03" length="0.25"/></geometry>
    </collision>
  </link>

  <link name="tool">
    <inertial>
      <origin xyz="0.02 0.0 0.0"/>
      <mass value="0.3"/>
      <inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.0003" iyz="0" izz="0.0003"/>
    </inertial>
  </link>

  <joint name="waist" type="revolute">
    <parent link="base_link"/>
    <child link="turret"/>
    <origin xyz="0 0 0.15"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8" upper="2.8" effort="40" velocity="2.5"/>
    <dynamics damping="0.4"/>
  </joint>

  <joint name="shoulder" type="revolute">
    <parent link="turret"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0.1"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.9" upper="1.9" effort="60" velocity="2.5"/>
    <dynamics damping="0.3"/>
  </joint>

  <joint name="elbow" type="revolute">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0.3 0 0" rpy="0 0.2 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.4" upper="2.4" effort="25" velocity="3.0"/>
    <dynamics damping="0.15"/>
  </joint>

  <joint name="tool_mount" type="fixed">
    <parent link="forearm"/>
    <child link="tool"/>
    <origin xyz="0.25 0 0"/>
  </joint>
</robot>
