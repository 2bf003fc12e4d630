<?xml version="1.0"?>
<robot name="laptop">
  <link name="base">
    <visual>
      <geometry><mesh filename="base.ply"/></geometry>
    </visual>
  </link>
  <link name="lid">
    <visual>
      <geometry><mesh filename="lid.ply"/></geometry>
    </visual>
  </link>
  <joint name="hinge" type="revolute">
    <parent link="base"/>
    <child link="lid"/>
    <origin xyz="0 0.105 0.018" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="0.0" upper="2.094" effort="1" velocity="1"/>
  </joint>
</robot>
