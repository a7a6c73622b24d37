<?xml version="1.0"?>
<!-- KUKA LBR iiwa 14 R820, kinematics and inertias as published with the open-source iiwa14 descriptions
     (the model pytorch_kinematics tests with): seven revolute joints, link lengths 0.36 / 0.42 / 0.40 /
     0.126 m. Written for the benchmarks of torch_cmtm (no meshes). -->
<robot name="lbr_iiwa">
  <link name="lbr_iiwa_link_0">
    <inertial><origin xyz="-0.1 0 0.07" rpy="0 0 0"/><mass value="0"/>
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.06" iyz="0" izz="0.03"/></inertial>
  </link>
  <joint name="lbr_iiwa_joint_1" type="revolute">
    <parent link="lbr_iiwa_link_0"/><child link="lbr_iiwa_link_1"/>
    <origin xyz="0 0 0.1575" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.96705972839" upper="2.96705972839" effort="300" velocity="10"/>
  </joint>
  <link name="lbr_iiwa_link_1">
    <inertial><origin xyz="0 -0.03 0.12" rpy="0 0 0"/><mass value="4"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.09" iyz="0" izz="0.02"/></inertial>
  </link>
  <joint name="lbr_iiwa_joint_2" type="revolute">
    <parent link="lbr_iiwa_link_1"/><child link="lbr_iiwa_link_2"/>
    <origin xyz="0 0 0.2025" rpy="1.57079632679 0 3.14159265359"/><axis xyz="0 0 1"/>
    <limit lower="-2.09439510239" upper="2.09439510239" effort="300" velocity="10"/>
  </joint>
  <link name="lbr_iiwa_link_2">
    <inertial><origin xyz="0.0003 0.059 0.042" rpy="0 0 0"/><mass value="4"/>
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.018" iyz="0" izz="0.044"/></inertial>
  </link>
  <joint name="lbr_iiwa_joint_3" type="revolute">
    <parent link="lbr_iiwa_link_2"/><child link="lbr_iiwa_link_3"/>
    <origin xyz="0 0.2045 0" rpy="1.57079632679 0 3.14159265359"/><axis xyz="0 0 1"/>
    <limit lower="-2.96705972839" upper="2.96705972839" effort="300" velocity="10"/>
  </joint>
  <link name="lbr_iiwa_link_3">
    <inertial><origin xyz="0 0.03 0.13" rpy="0 0 0"/><mass value="3"/>
      <inertia ixx="0.08" ixy="0" ixz="0" iyy="0.075" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="lbr_iiwa_joint_4" type="revolute">
    <parent link="lbr_iiwa_link_3"/><child link="lbr_iiwa_link_4"/>
    <origin xyz="0 0 0.2155" rpy="1.57079632679 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.09439510239" upper="2.09439510239" effort="300" velocity="10"/>
  </joint>
  <link name="lbr_iiwa_link_4">
    <inertial><origin xyz="0 0.067 0.034" rpy="0 0 0"/><mass value="2.7"/>
      <inertia ixx="0.03" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.029"/></inertial>
  </link>
  <joint name="lbr_iiwa_joint_5" type="revolute">
    <parent link="lbr_iiwa_link_4"/><child link="lbr_iiwa_link_5"/>
    <origin xyz="0 0.1845 0" rpy="-1.57079632679 3.14159265359 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.96705972839" upper="2.96705972839" effort="300" velocity="10"/>
  </joint>
  <link name="lbr_iiwa_link_5">
    <inertial><origin xyz="0.0001 0.021 0.076" rpy="0 0 0"/><mass value="1.7"/>
      <inertia ixx="0.02" ixy="0" ixz="0" iyy="0.018" iyz="0" izz="0.005"/></inertial>
  </link>
  <joint name="lbr_iiwa_joint_6" type="revolute">
    <parent link="lbr_iiwa_link_5"/><child link="lbr_iiwa_link_6"/>
    <origin xyz="0 0 0.2155" rpy="1.57079632679 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.09439510239" upper="2.09439510239" effort="300" velocity="10"/>
  </joint>
  <link name="lbr_iiwa_link_6">
    <inertial><origin xyz="0 0.0006 0.0004" rpy="0 0 0"/><mass value="1.8"/>
      <inertia ixx="0.005" ixy="0" ixz="0" iyy="0.0036" iyz="0" izz="0.0047"/></inertial>
  </link>
  <joint name="lbr_iiwa_joint_7" type="revolute">
    <parent link="lbr_iiwa_link_6"/><child link="lbr_iiwa_link_7"/>
    <origin xyz="0 0.081 0" rpy="-1.57079632679 3.14159265359 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.05432619099" upper="3.05432619099" effort="300" velocity="10"/>
  </joint>
  <link name="lbr_iiwa_link_7">
    <inertial><origin xyz="0 0 0.02" rpy="0 0 0"/><mass value="0.3"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
</robot>
