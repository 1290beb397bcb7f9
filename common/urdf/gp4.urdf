<?xml version="1.0"?>
<!--
  Yaskawa Motoman GP4, for plcsafe.

  Kinematics, joint limits, velocity limits and efforts are those of the public
  ROS-Industrial description (ros-industrial/motoman, motoman_gp4_support/urdf/gp4_macro.xacro),
  expanded from xacro: angles in radians, lengths in metres. The ROS-I "base" frame
  (base_link + 0.330 m, Yaskawa's robot coordinates) is left out on purpose: in plcsafe
  "base" always means base_link.

  Collision geometry is ours: the ROS-I meshes are replaced by a few cylinders and a sphere
  sized to the real arm (link radius 5-8 cm), because the safety curtain only needs a
  conservative, cheap-to-sample envelope. URDF cylinders are centred on their origin with
  their length along the local z axis; rpy "0 1.5707963267948966 0" turns that axis to +x,
  "1.5707963267948966 0 0" to -y. See docs/robot-model.md.
-->
<robot name="motoman_gp4">
  <link name="base_link">
    <!-- pedestal and S-axis housing, floor to the L-axis height -->
    <collision>
      <origin xyz="0 0 0.165" rpy="0 0 0"/>
      <geometry><cylinder radius="0.100" length="0.330"/></geometry>
    </collision>
  </link>
  <link name="link_1_s">
    <!-- shoulder housing around the L axis (joint 2, along y) -->
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.075" length="0.170"/></geometry>
    </collision>
  </link>
  <link name="link_2_l">
    <!-- upper arm, shoulder to elbow along z -->
    <collision>
      <origin xyz="0 0 0.130" rpy="0 0 0"/>
      <geometry><cylinder radius="0.060" length="0.260"/></geometry>
    </collision>
  </link>
  <link name="link_3_u">
    <!-- elbow housing around the U axis (joint 3, along y) -->
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.060" length="0.150"/></geometry>
    </collision>
    <!-- forearm, elbow to wrist along x at the R-axis height -->
    <collision>
      <origin xyz="0.145 0 0.015" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.050" length="0.290"/></geometry>
    </collision>
  </link>
  <link name="link_4_r">
    <!-- wrist housing around the B axis -->
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.060"/></geometry>
    </collision>
  </link>
  <link name="link_5_b">
    <!-- wrist to flange along x -->
    <collision>
      <origin xyz="0.030 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.045" length="0.060"/></geometry>
    </collision>
  </link>
  <link name="link_6_t">
    <!-- flange plus a small tool stub reaching 0.040 m beyond tool0 -->
    <collision>
      <origin xyz="0.076 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.035" length="0.072"/></geometry>
    </collision>
  </link>
  <link name="tool0"/>

  <joint name="joint_1_s" type="revolute">
    <parent link="base_link"/>
    <child link="link_1_s"/>
    <origin xyz="0 0 0.330" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <!-- +-170 deg, 465 deg/s -->
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="220.5" velocity="8.115781021773632"/>
  </joint>
  <joint name="joint_2_l" type="revolute">
    <parent link="link_1_s"/>
    <child link="link_2_l"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <!-- -110..130 deg, 465 deg/s -->
    <limit lower="-1.9198621771937625" upper="2.2689280275926285" effort="305.76" velocity="8.115781021773632"/>
  </joint>
  <joint name="joint_3_u" type="revolute">
    <parent link="link_2_l"/>
    <child link="link_3_u"/>
    <origin xyz="0 0 0.260" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <!-- -65..200 deg, 525 deg/s -->
    <limit lower="-1.1344640137963142" upper="3.490658503988659" effort="95.55" velocity="9.16297857297023"/>
  </joint>
  <joint name="joint_4_r" type="revolute">
    <parent link="link_3_u"/>
    <child link="link_4_r"/>
    <origin xyz="0.290 0 0.015" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <!-- +-200 deg, 565 deg/s -->
    <limit lower="-3.490658503988659" upper="3.490658503988659" effort="48.02" velocity="9.861110273767961"/>
  </joint>
  <joint name="joint_5_b" type="revolute">
    <parent link="link_4_r"/>
    <child link="link_5_b"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <!-- +-123 deg, 565 deg/s -->
    <limit lower="-2.1467549799530254" upper="2.1467549799530254" effort="38.42" velocity="9.861110273767961"/>
  </joint>
  <joint name="joint_6_t" type="revolute">
    <parent link="link_5_b"/>
    <child link="link_6_t"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <!-- +-455 deg, 1000 deg/s -->
    <limit lower="-7.941248096574199" upper="7.941248096574199" effort="16.46" velocity="17.453292519943297"/>
  </joint>
  <joint name="joint_6_t-tool0" type="fixed">
    <!-- ROS-I tool0 convention: z out of the flange (rpy 180, -90, 0 deg) -->
    <origin xyz="0.072 0 0" rpy="3.141592653589793 -1.5707963267948966 0"/>
    <parent link="link_6_t"/>
    <child link="tool0"/>
  </joint>
</robot>
