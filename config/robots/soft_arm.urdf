<?xml version="1.0"?>
<!-- soft_arm: rigid-body model of the bionic soft arm after Pilch et al. (Fig. 2), for the
     quasi-static TCP force estimator (estimators/quasi_static.py) and the plant (gatewayd/sim/soft_arm.py).
     No meshes. SI units (m, kg, kg*m^2, rad, rad/s, N*m).

     q in R^7, paper order q = [q1 q2 q3 | q4 q5 q6 q7] = [rot1 rot2 rot3 | seg1 seg2 seg3 seg4]:
       q1..q3  rotation angles of the three pneumatic rotary drives (axis: the module's z axis),
       q4..q7  bending angles of the four bellows segments (each one revolute bending joint
               about the segment's y axis at the middle of the segment: the pseudo-rigid-body
               approximation of a constant-curvature bellows, two rigid half segments).
     Kinematic chain, base (world, z up) to tool (the order of the model's joints, which
     differs from the paper's order of q):
       base - rot1 (0.07 m) - seg1 (0.20 m) - rot2 (0.07 m) - seg2 (0.20 m) - rot3 (0.07 m)
            - seg3 (0.20 m) - seg4 (0.20 m) - gripper (0.04 m) - tcp
     Length 3 x 0.07 + 4 x 0.20 + 0.04 = 1.05 m (straight). Masses: rotary drive module 0.35 kg,
     bellows segment 0.30 kg (0.15 kg per half), gripper 0.20 kg; 2.45 kg in all. Inertias: solid
     cylinders (rotary r = 0.05 m, bellows r = 0.045 m, gripper r = 0.04 m).
     The tool-centre-point frame "tcp" (the paper's T) is at the gripper's end; its z axis
     (z^T) is the tool axis, pointing out of the arm. All joints are at 0 for the straight arm
     pointing up (z^W). Fixed links are merged into their parent bodies by the URDF parser and
     stay available as frames. -->
<robot name="soft_arm">
  <link name="base_link"/>
  <joint name="rot1" type="revolute">
    <parent link="base_link"/>
    <child link="rot1_link"/>
    <origin xyz="0 0 0.0000" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" velocity="1.0" effort="6.0"/>
  </joint>
  <link name="rot1_link">
    <inertial>
      <origin xyz="0 0 0.0350" rpy="0 0 0"/>
      <mass value="0.350"/>
      <inertia ixx="3.6167e-04" ixy="0" ixz="0" iyy="3.6167e-04" iyz="0" izz="4.3750e-04"/>
    </inertial>
  </link>
  <joint name="seg1_base" type="fixed">
    <parent link="rot1_link"/>
    <child link="seg1_lower"/>
    <origin xyz="0 0 0.0700" rpy="0 0 0"/>
  </joint>
  <link name="seg1_lower">
    <inertial>
      <origin xyz="0 0 0.0500" rpy="0 0 0"/>
      <mass value="0.150"/>
      <inertia ixx="2.0094e-04" ixy="0" ixz="0" iyy="2.0094e-04" iyz="0" izz="1.5187e-04"/>
    </inertial>
  </link>
  <joint name="seg1" type="revolute">
    <parent link="seg1_lower"/>
    <child link="seg1_upper"/>
    <origin xyz="0 0 0.1000" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.0" upper="1.0" velocity="1.0" effort="15.0"/>
  </joint>
  <link name="seg1_upper">
    <inertial>
      <origin xyz="0 0 0.0500" rpy="0 0 0"/>
      <mass value="0.150"/>
      <inertia ixx="2.0094e-04" ixy="0" ixz="0" iyy="2.0094e-04" iyz="0" izz="1.5187e-04"/>
    </inertial>
  </link>
  <joint name="rot2" type="revolute">
    <parent link="seg1_upper"/>
    <child link="rot2_link"/>
    <origin xyz="0 0 0.1000" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" velocity="1.0" effort="6.0"/>
  </joint>
  <link name="rot2_link">
    <inertial>
      <origin xyz="0 0 0.0350" rpy="0 0 0"/>
      <mass value="0.350"/>
      <inertia ixx="3.6167e-04" ixy="0" ixz="0" iyy="3.6167e-04" iyz="0" izz="4.3750e-04"/>
    </inertial>
  </link>
  <joint name="seg2_base" type="fixed">
    <parent link="rot2_link"/>
    <child link="seg2_lower"/>
    <origin xyz="0 0 0.0700" rpy="0 0 0"/>
  </joint>
  <link name="seg2_lower">
    <inertial>
      <origin xyz="0 0 0.0500" rpy="0 0 0"/>
      <mass value="0.150"/>
      <inertia ixx="2.0094e-04" ixy="0" ixz="0" iyy="2.0094e-04" iyz="0" izz="1.5187e-04"/>
    </inertial>
  </link>
  <joint name="seg2" type="revolute">
    <parent link="seg2_lower"/>
    <child link="seg2_upper"/>
    <origin xyz="0 0 0.1000" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.0" upper="1.0" velocity="1.0" effort="15.0"/>
  </joint>
  <link name="seg2_upper">
    <inertial>
      <origin xyz="0 0 0.0500" rpy="0 0 0"/>
      <mass value="0.150"/>
      <inertia ixx="2.0094e-04" ixy="0" ixz="0" iyy="2.0094e-04" iyz="0" izz="1.5187e-04"/>
    </inertial>
  </link>
  <joint name="rot3" type="revolute">
    <parent link="seg2_upper"/>
    <child link="rot3_link"/>
    <origin xyz="0 0 0.1000" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" velocity="1.0" effort="6.0"/>
  </joint>
  <link name="rot3_link">
    <inertial>
      <origin xyz="0 0 0.0350" rpy="0 0 0"/>
      <mass value="0.350"/>
      <inertia ixx="3.6167e-04" ixy="0" ixz="0" iyy="3.6167e-04" iyz="0" izz="4.3750e-04"/>
    </inertial>
  </link>
  <joint name="seg3_base" type="fixed">
    <parent link="rot3_link"/>
    <child link="seg3_lower"/>
    <origin xyz="0 0 0.0700" rpy="0 0 0"/>
  </joint>
  <link name="seg3_lower">
    <inertial>
      <origin xyz="0 0 0.0500" rpy="0 0 0"/>
      <mass value="0.150"/>
      <inertia ixx="2.0094e-04" ixy="0" ixz="0" iyy="2.0094e-04" iyz="0" izz="1.5187e-04"/>
    </inertial>
  </link>
  <joint name="seg3" type="revolute">
    <parent link="seg3_lower"/>
    <child link="seg3_upper"/>
    <origin xyz="0 0 0.1000" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.0" upper="1.0" velocity="1.0" effort="15.0"/>
  </joint>
  <link name="seg3_upper">
    <inertial>
      <origin xyz="0 0 0.0500" rpy="0 0 0"/>
      <mass value="0.150"/>
      <inertia ixx="2.0094e-04" ixy="0" ixz="0" iyy="2.0094e-04" iyz="0" izz="1.5187e-04"/>
    </inertial>
  </link>
  <joint name="seg4_base" type="fixed">
    <parent link="seg3_upper"/>
    <child link="seg4_lower"/>
    <origin xyz="0 0 0.1000" rpy="0 0 0"/>
  </joint>
  <link name="seg4_lower">
    <inertial>
      <origin xyz="0 0 0.0500" rpy="0 0 0"/>
      <mass value="0.150"/>
      <inertia ixx="2.0094e-04" ixy="0" ixz="0" iyy="2.0094e-04" iyz="0" izz="1.5187e-04"/>
    </inertial>
  </link>
  <joint name="seg4" type="revolute">
    <parent link="seg4_lower"/>
    <child link="seg4_upper"/>
    <origin xyz="0 0 0.1000" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.0" upper="1.0" velocity="1.0" effort="15.0"/>
  </joint>
  <link name="seg4_upper">
    <inertial>
      <origin xyz="0 0 0.0500" rpy="0 0 0"/>
      <mass value="0.150"/>
      <inertia ixx="2.0094e-04" ixy="0" ixz="0" iyy="2.0094e-04" iyz="0" izz="1.5187e-04"/>
    </inertial>
  </link>
  <joint name="gripper_mount" type="fixed">
    <parent link="seg4_upper"/>
    <child link="gripper"/>
    <origin xyz="0 0 0.1000" rpy="0 0 0"/>
  </joint>
  <link name="gripper">
    <inertial>
      <origin xyz="0 0 0.0200" rpy="0 0 0"/>
      <mass value="0.200"/>
      <inertia ixx="1.0667e-04" ixy="0" ixz="0" iyy="1.0667e-04" iyz="0" izz="1.6000e-04"/>
    </inertial>
  </link>
  <joint name="tcp_joint" type="fixed">
    <parent link="gripper"/>
    <child link="tcp"/>
    <origin xyz="0 0 0.0400" rpy="0 0 0"/>
  </joint>
  <link name="tcp"/>

</robot>
