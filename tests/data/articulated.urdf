<?xml version="1.0"?>
<!-- Fixture for tests/test_io.py: every supported joint type, folded geometry-less links, rotated joint
     origins, non-unit axes, primitives and OBJ/STL/DAE meshes (relative and package:// filenames). -->
<robot name="fixture_tool">
  <!-- Geometry-less base link: its fixed joint folds into the model's root_offset. -->
  <link name="world"/>
  <joint name="world_to_base" type="fixed">
    <parent link="world"/>
    <child link="base"/>
    <origin xyz="0.1 -0.2 0.3" rpy="0.3 -0.2 0.5"/>
  </joint>

  <link name="base">
    <visual>
      <origin xyz="0.01 0 0.02" rpy="0 0.1 0"/>
      <geometry><box size="0.1 0.04 0.02"/></geometry>
    </visual>
    <visual>
      <origin xyz="-0.05 0 0"/>
      <geometry><sphere radius="0.015"/></geometry>
    </visual>
  </link>

  <!-- Revolute, rotated origin, non-unit axis. -->
  <joint name="hinge" type="revolute">
    <parent link="base"/>
    <child link="arm"/>
    <origin xyz="0.05 0.01 0" rpy="0.2 0.4 -0.3"/>
    <axis xyz="0.3 -1 2"/>
    <limit lower="-0.8" upper="1.2" effort="1" velocity="1"/>
  </joint>
  <link name="arm">
    <visual>
      <origin xyz="0.04 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.01" length="0.08"/></geometry>
    </visual>
    <visual>
      <origin xyz="0.08 0 0" rpy="0.1 0.2 0.3"/>
      <geometry><mesh filename="meshes/tiny.obj" scale="0.5 1 2"/></geometry>
    </visual>
  </link>

  <!-- Fixed joint to a geometry-less link, then the prismatic joint: folds into the prismatic origin. -->
  <joint name="arm_to_mount" type="fixed">
    <parent link="arm"/>
    <child link="slide_mount"/>
    <origin xyz="0.06 0 0.01" rpy="-0.4 0.1 0.7"/>
  </joint>
  <link name="slide_mount"/>
  <joint name="slide" type="prismatic">
    <parent link="slide_mount"/>
    <child link="slider"/>
    <origin xyz="0.01 0.02 0" rpy="0.5 0 -0.2"/>
    <axis xyz="0.6 0 0.8"/>
    <limit lower="-0.01" upper="0.05" effort="1" velocity="1"/>
  </joint>
  <link name="slider">
    <visual>
      <origin xyz="0 0 0.005"/>
      <geometry><sphere radius="0.008"/></geometry>
    </visual>
  </link>

  <!-- Continuous joint to a geometry-less link, then a fixed joint: folds into child_offset. -->
  <joint name="spin" type="continuous">
    <parent link="base"/>
    <child link="hub"/>
    <origin xyz="-0.03 0.02 0.01" rpy="1.0 -0.5 0.25"/>
    <axis xyz="0 2 0"/>
  </joint>
  <link name="hub"/>
  <joint name="hub_to_wheel" type="fixed">
    <parent link="hub"/>
    <child link="wheel"/>
    <origin xyz="0.02 0 -0.01" rpy="0.3 0.6 -0.9"/>
  </joint>
  <!-- Collision geometry only (no visual), package:// filename. -->
  <link name="wheel">
    <collision>
      <origin xyz="0.001 0.002 0.003" rpy="0 0 0.5"/>
      <geometry><mesh filename="package://wbp_fixture/meshes/wedge.stl"/></geometry>
    </collision>
  </link>

  <!-- Fixed joint between two parts; COLLADA mesh in centimetres. -->
  <joint name="cap_joint" type="fixed">
    <parent link="base"/>
    <child link="cap"/>
    <origin xyz="0 0 0.03" rpy="0 0 1.2"/>
  </joint>
  <link name="cap">
    <visual>
      <geometry><mesh filename="meshes/box_cm.dae"/></geometry>
    </visual>
  </link>

  <!-- A geometry-less leaf (a tool frame): dropped from the model. -->
  <joint name="tip_joint" type="revolute">
    <parent link="arm"/>
    <child link="tip_frame"/>
    <origin xyz="0.1 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  <link name="tip_frame"/>
</robot>
