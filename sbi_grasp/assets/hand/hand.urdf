<?xml version="1.0" ?>
<!--
  Free-floating parallel-jaw hand built from box primitives, laid out like VGN's Panda hand:
  link frame at the flange, approach axis +z, fingers opening along +/-y.
  - palm: 0.062 x 0.200 x 0.066 m (z in [0, 0.066]) plus a 0.040 x 0.120 x 0.026 m back plate
    (z in [-0.026, 0]); the VGN collision hull spans 0.063 x 0.204 x 0.092 m.
  - fingers: 0.021 (x) x 0.020 (y) x 0.0538 (z) m boxes on prismatic joints at z = 0.0584,
    travel 0..0.04 m each, so the opening is 0..0.08 m and the tips are at z = 0.1122; the part
    below the palm is 0.046 m long (finger depth 0.05 m as in VGN).
  - the base inertial frame sits at z = 0.04 like VGN's, so a pose given for the link frame must be
    converted to the centre-of-mass frame that pybullet places.
  The fingers mimic each other; pybullet ignores <mimic>, the simulator adds a gear constraint.
-->
<robot name="sbi_grasp_hand">

  <link name="hand">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.04"/>
      <mass value="0.81"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0.033"/>
      <geometry><box size="0.062 0.200 0.066"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 -0.013"/>
      <geometry><box size="0.040 0.120 0.026"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0.033"/>
      <geometry><box size="0.062 0.200 0.066"/></geometry>
    </collision>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 -0.013"/>
      <geometry><box size="0.040 0.120 0.026"/></geometry>
    </collision>
  </link>

  <joint name="finger_joint_left" type="prismatic">
    <parent link="hand"/>
    <child link="finger_left"/>
    <origin rpy="0 0 0" xyz="0 0 0.0584"/>
    <axis xyz="0 1 0"/>
    <limit effort="20" lower="0.0" upper="0.04" velocity="0.2"/>
  </joint>

  <link name="finger_left">
    <contact>
      <friction_anchor/>
      <stiffness value="30000.0"/>
      <damping value="1000.0"/>
      <spinning_friction value="0.1"/>
      <lateral_friction value="1.0"/>
    </contact>
    <inertial>
      <origin rpy="0 0 0" xyz="0 0.01 0.027"/>
      <mass value="0.1"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0.01 0.0269"/>
      <geometry><box size="0.021 0.020 0.0538"/></geometry>
      <material name="dark"><color rgba="0.3 0.3 0.3 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0.01 0.0269"/>
      <geometry><box size="0.021 0.020 0.0538"/></geometry>
    </collision>
  </link>

  <joint name="finger_joint_right" type="prismatic">
    <parent link="hand"/>
    <child link="finger_right"/>
    <origin rpy="0 0 0" xyz="0 0 0.0584"/>
    <axis xyz="0 -1 0"/>
    <limit effort="20" lower="0.0" upper="0.04" velocity="0.2"/>
    <mimic joint="finger_joint_left"/>
  </joint>

  <link name="finger_right">
    <contact>
      <friction_anchor/>
      <stiffness value="30000.0"/>
      <damping value="1000.0"/>
      <spinning_friction value="0.1"/>
      <lateral_friction value="1.0"/>
    </contact>
    <inertial>
      <origin rpy="0 0 0" xyz="0 -0.01 0.027"/>
      <mass value="0.1"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 -0.01 0.0269"/>
      <geometry><box size="0.021 0.020 0.0538"/></geometry>
      <material name="dark"><color rgba="0.3 0.3 0.3 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 -0.01 0.0269"/>
      <geometry><box size="0.021 0.020 0.0538"/></geometry>
    </collision>
  </link>

</robot>
