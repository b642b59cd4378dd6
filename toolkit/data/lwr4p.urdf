<?xml version="1.0"?>
<!-- KUKA LWR4+ from standard DH parameters (a_i = 0):
     alpha = [pi/2, -pi/2, -pi/2, pi/2, pi/2, -pi/2, 0]
     d     = [0.3105, 0, 0.40, 0, 0.39, 0, 0.078] m (d1 = 0.11 + 0.2005; 0.078 m flange)
     Joint i rotates about z of DH frame i-1; the fixed part Tz(d_i) Rx(alpha_i) of each DH
     transform is the origin of the next joint (and of the flange for i = 7).
     Limits: +-170 deg on joints 1,3,5,7, +-120 deg on 2,4,6;
     velocity 110, 110, 128, 128, 204, 184, 184 deg/s. Generated from these numbers; see
     tests/test_robot.py, which holds this file against the DH product. -->
<robot name="kuka_lwr4p">
  <link name="lwr_base_link"/>
  <link name="lwr_link_1"/>
  <link name="lwr_link_2"/>
  <link name="lwr_link_3"/>
  <link name="lwr_link_4"/>
  <link name="lwr_link_5"/>
  <link name="lwr_link_6"/>
  <link name="lwr_link_7"/>
  <link name="lwr_flange"/>
  <joint name="lwr_joint_1" type="revolute">
    <parent link="lwr_base_link"/>
    <child link="lwr_link_1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" velocity="1.9198621771937625" effort="200"/>
  </joint>
  <joint name="lwr_joint_2" type="revolute">
    <parent link="lwr_link_1"/>
    <child link="lwr_link_2"/>
    <origin xyz="0 0 0.3105" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" velocity="1.9198621771937625" effort="200"/>
  </joint>
  <joint name="lwr_joint_3" type="revolute">
    <parent link="lwr_link_2"/>
    <child link="lwr_link_3"/>
    <origin xyz="0 0 0.0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" velocity="2.234021442552742" effort="200"/>
  </joint>
  <joint name="lwr_joint_4" type="revolute">
    <parent link="lwr_link_3"/>
    <child link="lwr_link_4"/>
    <origin xyz="0 0 0.4" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" velocity="2.234021442552742" effort="200"/>
  </joint>
  <joint name="lwr_joint_5" type="revolute">
    <parent link="lwr_link_4"/>
    <child link="lwr_link_5"/>
    <origin xyz="0 0 0.0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" velocity="3.5604716740684323" effort="200"/>
  </joint>
  <joint name="lwr_joint_6" type="revolute">
    <parent link="lwr_link_5"/>
    <child link="lwr_link_6"/>
    <origin xyz="0 0 0.39" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" velocity="3.2114058236695664" effort="200"/>
  </joint>
  <joint name="lwr_joint_7" type="revolute">
    <parent link="lwr_link_6"/>
    <child link="lwr_link_7"/>
    <origin xyz="0 0 0.0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" velocity="3.2114058236695664" effort="200"/>
  </joint>
  <joint name="lwr_flange_joint" type="fixed">
    <parent link="lwr_link_7"/>
    <child link="lwr_flange"/>
    <origin xyz="0 0 0.078" rpy="0 0 0"/>
  </joint>
</robot>
