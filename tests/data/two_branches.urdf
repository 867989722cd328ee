<?xml version="1.0"?>
<!-- Fixture for tests/test_io.py: a geometry-less base with two part branches (fixed and revolute), so the
     second part is reached from the root part through the base link. -->
<robot name="two_branches">
  <link name="base_frame"/>
  <joint name="base_to_body" type="fixed">
    <parent link="base_frame"/>
    <child link="body"/>
    <origin xyz="0.02 0 0.01" rpy="0.1 0.2 0.3"/>
  </joint>
  <link name="body">
    <visual><geometry><box size="0.05 0.02 0.01"/></geometry></visual>
  </link>
  <joint name="base_to_jaw" type="revolute">
    <parent link="base_frame"/>
    <child link="jaw"/>
    <origin xyz="-0.01 0.03 0" rpy="-0.3 0.4 0.9"/>
    <axis xyz="1 1 0"/>
    <limit lower="-0.5" upper="0.5" effort="1" velocity="1"/>
  </joint>
  <link name="jaw">
    <visual>
      <origin xyz="0.02 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.004" length="0.04"/></geometry>
    </visual>
  </link>
</robot>
