<?xml version="1.0"?>
<!-- arm7: generic 7-DOF torque-controlled serial arm (KUKA iiwa 7 R800-like kinematics,
     ~20 kg moving mass). No meshes. SI units (m, kg, kg*m^2, rad, rad/s, N*m).
     Joint axes alternate z / y / z / -y / z / y / z; the flange is 0.045 m past joint7,
     the tool centre point frame "tcp" is 0.100 m past the flange along the flange z axis.
     Inertia tensors: tilted solid cylinders about each link centre of mass. -->
<robot name="arm7">
  <link name="base_link"/>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0.1575" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" velocity="1.7104" effort="176"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0.0 -0.025 0.10125" rpy="0 0 0"/>
      <mass value="3.9"/>
      <inertia ixx="0.018097" ixy="0.000024" ixz="-0.000251" iyy="0.018027" iyz="0.000811" izz="0.009640"/>
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.2025" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0944" upper="2.0944" velocity="1.7104" effort="176"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0.0 0.03 0.10225" rpy="0 0 0"/>
      <mass value="4.0"/>
      <inertia ixx="0.018829" ixy="0.000037" ixz="0.000318" iyy="0.018722" iyz="-0.001026" izz="0.009930"/>
    </inertial>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0 0 0.2045" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" velocity="1.7453" effort="110"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0.0 0.025 0.10775" rpy="0 0 0"/>
      <mass value="3.2"/>
      <inertia ixx="0.015759" ixy="0.000016" ixz="-0.000212" iyy="0.015712" iyz="0.000685" izz="0.006818"/>
    </inertial>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="0 0 0.2155" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.0944" upper="2.0944" velocity="2.2689" effort="110"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="link4">
    <inertial>
      <origin xyz="0.0 -0.03 0.09225" rpy="0 0 0"/>
      <mass value="3.3"/>
      <inertia ixx="0.012842" ixy="0.000017" ixz="0.000172" iyy="0.012793" iyz="-0.000558" izz="0.007030"/>
    </inertial>
  </link>
  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0 0 0.1845" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9671" upper="2.9671" velocity="2.4435" effort="110"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="link5">
    <inertial>
      <origin xyz="0.0 -0.02 0.10775" rpy="0 0 0"/>
      <mass value="2.4"/>
      <inertia ixx="0.011443" ixy="0.000016" ixz="-0.000189" iyy="0.011395" iyz="0.000610" izz="0.004378"/>
    </inertial>
  </link>
  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0 0 0.2155" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0944" upper="2.0944" velocity="3.1416" effort="40"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="link6">
    <inertial>
      <origin xyz="0.0 0.01 0.04050" rpy="0 0 0"/>
      <mass value="1.9"/>
      <inertia ixx="0.002476" ixy="-0.000003" ixz="-0.000017" iyy="0.002484" iyz="0.000056" izz="0.002865"/>
    </inertial>
  </link>
  <joint name="joint7" type="revolute">
    <parent link="link6"/>
    <child link="link7"/>
    <origin xyz="0 0 0.081" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0543" upper="3.0543" velocity="3.1416" effort="40"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="link7">
    <inertial>
      <origin xyz="0.0 0.0 0.06000" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.002047" ixy="-0.000000" ixz="0.000000" iyy="0.002047" iyz="0.000000" izz="0.001215"/>
    </inertial>
  </link>
  <joint name="flange_joint" type="fixed">
    <parent link="link7"/>
    <child link="flange"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
  </joint>
  <link name="flange"/>
  <joint name="tcp_joint" type="fixed">
    <parent link="flange"/>
    <child link="tcp"/>
    <origin xyz="0 0 0.100" rpy="0 0 0"/>
  </joint>
  <link name="tcp"/>
</robot>
