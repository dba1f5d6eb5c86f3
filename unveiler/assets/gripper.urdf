<?xml version="1.0"?>
<!-- Unveiler's floating parallel-jaw gripper.
     Frame: origin at the palm's centre; local +x is the push direction, local y the closing axis,
     local -z points down the fingers. Each finger slides on a prismatic joint along the closing
     axis; the joint value is the distance in metres from the centre line to the finger's inner
     face, so the aperture (gap between the inner faces) is the sum of the two joint values.
     Aperture limits: 0 (closed) to 0.11 m (each joint 0 .. 0.055 m); the planners command 0.02 to
     0.10 m (unveiler.core.geometry.GripperSpec). Fingers: 0.02 m along x, 0.01 m thick, 0.06 m long.
     The simulator loads the URDF unveiler.sim.gripper.gripper_urdf generates from a GripperSpec;
     this file is the compact gripper's reference, which a test holds the generated one to. -->
<robot name="unveiler_parallel_gripper">
  <link name="palm">
    <inertial>
      <origin xyz="0 0 0.01"/>
      <mass value="0.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.0002" iyz="0" izz="0.001"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.01"/>
      <geometry><box size="0.03 0.14 0.02"/></geometry>
      <material name="grey"><color rgba="0.5 0.5 0.55 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0.01"/>
      <geometry><box size="0.03 0.14 0.02"/></geometry>
    </collision>
  </link>
  <link name="left_finger">
    <inertial>
      <origin xyz="0 0.005 -0.03"/>
      <mass value="0.05"/>
      <inertia ixx="0.00002" ixy="0" ixz="0" iyy="0.00002" iyz="0" izz="0.000005"/>
    </inertial>
    <visual>
      <origin xyz="0 0.005 -0.03"/>
      <geometry><box size="0.02 0.01 0.06"/></geometry>
      <material name="dark"><color rgba="0.2 0.2 0.25 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0.005 -0.03"/>
      <geometry><box size="0.02 0.01 0.06"/></geometry>
    </collision>
  </link>
  <link name="right_finger">
    <inertial>
      <origin xyz="0 -0.005 -0.03"/>
      <mass value="0.05"/>
      <inertia ixx="0.00002" ixy="0" ixz="0" iyy="0.00002" iyz="0" izz="0.000005"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.005 -0.03"/>
      <geometry><box size="0.02 0.01 0.06"/></geometry>
      <material name="dark"><color rgba="0.2 0.2 0.25 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 -0.005 -0.03"/>
      <geometry><box size="0.02 0.01 0.06"/></geometry>
    </collision>
  </link>
  <joint name="left_finger_joint" type="prismatic">
    <parent link="palm"/>
    <child link="left_finger"/>
    <origin xyz="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0.0" upper="0.055" effort="40" velocity="0.2"/>
  </joint>
  <joint name="right_finger_joint" type="prismatic">
    <parent link="palm"/>
    <child link="right_finger"/>
    <origin xyz="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.0" upper="0.055" effort="40" velocity="0.2"/>
  </joint>
</robot>
