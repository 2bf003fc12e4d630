<?xml version="1.0"?>
<robot name="ruler">
  <link name="seg1">
    <visual>
      <geometry><mesh filename="seg1.ply"/></geometry>
    </visual>
  </link>
  <link name="seg2">
    <visual>
      <geometry><mesh filename="seg2.ply"/></geometry>
    </visual>
  </link>
  <link name="seg3">
    <visual>
      <geometry><mesh filename="seg3.ply"/></geometry>
    </visual>
  </link>
  <joint name="fold1" type="revolute">
    <parent link="seg1"/>
    <child link="seg2"/>
    <origin xyz="0.12 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.618" upper="2.618" effort="1" velocity="1"/>
  </joint>
  <joint name="fold2" type="revolute">
    <parent link="seg2"/>
    <child link="seg3"/>
    <origin xyz="0.12 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.618" upper="2.618" effort="1" velocity="1"/>
  </joint>
</robot>
