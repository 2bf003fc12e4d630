<?xml version="1.0"?>
<robot name="scissors">
  <link name="blade_a">
    <visual>
      <geometry><mesh filename="blade_a.ply"/></geometry>
    </visual>
  </link>
  <link name="blade_b">
    <visual>
      <geometry><mesh filename="blade_b.ply"/></geometry>
    </visual>
  </link>
  <joint name="pivot" type="revolute">
    <parent link="blade_a"/>
    <child link="blade_b"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0.0" upper="0.785" effort="1" velocity="1"/>
  </joint>
</robot>
