<?xml version="1.0" ?>
<!--
  The Panda hand of VGN's benchmark as box primitives, written by fit_boxes.py (next to this
  file) with tolerance 0.002 m (0.0005 m on the pads' side): horizontal layers of
  the convex hulls of pybullet_data's franka_panda/meshes/collision/hand.obj and finger.obj,
  grown by pybullet's 1 mm collision margin. Link frame at the flange, approach axis +z,
  fingers opening along +/-y; finger joints at z = 0.0584, travel 0..0.04 m
  each. Masses, inertias, joint limits and contact parameters are those of VGN's
  panda/hand.urdf; the base inertial frame sits at z = 0.04.
  The fingers mimic each other; pybullet ignores <mimic>, the simulator adds a gear constraint.
-->
<robot name="sbi_grasp_hand">

  <link name="hand">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.04"/>
      <mass value="0.81"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/>
    </inertial>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00002 -0.06091 -0.02543"/>
      <geometry><box size="0.01105 0.05917 0.00300"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00002 -0.06091 -0.02543"/>
      <geometry><box size="0.01105 0.05917 0.00300"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00002 -0.05561 -0.02293"/>
      <geometry><box size="0.01640 0.07565 0.00200"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00002 -0.05561 -0.02293"/>
      <geometry><box size="0.01640 0.07565 0.00200"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00002 -0.05031 -0.02093"/>
      <geometry><box size="0.02174 0.09214 0.00200"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00002 -0.05031 -0.02093"/>
      <geometry><box size="0.02174 0.09214 0.00200"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00002 -0.04500 -0.01893"/>
      <geometry><box size="0.02709 0.10862 0.00200"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00002 -0.04500 -0.01893"/>
      <geometry><box size="0.02709 0.10862 0.00200"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00002 -0.03913 -0.01694"/>
      <geometry><box size="0.03243 0.12396 0.00200"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00002 -0.03913 -0.01694"/>
      <geometry><box size="0.03243 0.12396 0.00200"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00002 -0.03290 -0.01494"/>
      <geometry><box size="0.03778 0.13858 0.00200"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00002 -0.03290 -0.01494"/>
      <geometry><box size="0.03778 0.13858 0.00200"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00003 -0.02667 -0.01294"/>
      <geometry><box size="0.04312 0.15320 0.00200"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00003 -0.02667 -0.01294"/>
      <geometry><box size="0.04312 0.15320 0.00200"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00003 -0.02043 -0.01094"/>
      <geometry><box size="0.04847 0.16782 0.00200"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00003 -0.02043 -0.01094"/>
      <geometry><box size="0.04847 0.16782 0.00200"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00003 -0.01387 -0.00895"/>
      <geometry><box size="0.05381 0.18178 0.00200"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00003 -0.01387 -0.00895"/>
      <geometry><box size="0.05381 0.18178 0.00200"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00001 -0.01040 -0.00695"/>
      <geometry><box size="0.05843 0.18879 0.00200"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00001 -0.01040 -0.00695"/>
      <geometry><box size="0.05843 0.18879 0.00200"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00000 -0.00842 -0.00483"/>
      <geometry><box size="0.06057 0.19283 0.00225"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00000 -0.00842 -0.00483"/>
      <geometry><box size="0.06057 0.19283 0.00225"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00000 -0.00716 -0.00233"/>
      <geometry><box size="0.06319 0.19544 0.00275"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00000 -0.00716 -0.00233"/>
      <geometry><box size="0.06319 0.19544 0.00275"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00000 -0.00603 0.00067"/>
      <geometry><box size="0.06522 0.19782 0.00325"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00000 -0.00603 0.00067"/>
      <geometry><box size="0.06522 0.19782 0.00325"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00001 -0.00495 0.00441"/>
      <geometry><box size="0.06524 0.20007 0.00424"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00001 -0.00495 0.00441"/>
      <geometry><box size="0.06524 0.20007 0.00424"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00001 -0.00397 0.01053"/>
      <geometry><box size="0.06500 0.20193 0.00799"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00001 -0.00397 0.01053"/>
      <geometry><box size="0.06500 0.20193 0.00799"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00001 -0.00289 0.01852"/>
      <geometry><box size="0.06098 0.20296 0.00799"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00001 -0.00289 0.01852"/>
      <geometry><box size="0.06098 0.20296 0.00799"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00001 -0.00200 0.02651"/>
      <geometry><box size="0.05696 0.20364 0.00799"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00001 -0.00200 0.02651"/>
      <geometry><box size="0.05696 0.20364 0.00799"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00000 -0.00134 0.03450"/>
      <geometry><box size="0.05294 0.20384 0.00799"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00000 -0.00134 0.03450"/>
      <geometry><box size="0.05294 0.20384 0.00799"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00000 -0.00071 0.04249"/>
      <geometry><box size="0.04891 0.20400 0.00799"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00000 -0.00071 0.04249"/>
      <geometry><box size="0.04891 0.20400 0.00799"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00000 -0.00038 0.05048"/>
      <geometry><box size="0.04489 0.20353 0.00799"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00000 -0.00038 0.05048"/>
      <geometry><box size="0.04489 0.20353 0.00799"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00000 -0.00008 0.05760"/>
      <geometry><box size="0.04087 0.20301 0.00624"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00000 -0.00008 0.05760"/>
      <geometry><box size="0.04087 0.20301 0.00624"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00000 0.00000 0.06209"/>
      <geometry><box size="0.03772 0.19918 0.00275"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00000 0.00000 0.06209"/>
      <geometry><box size="0.03772 0.19918 0.00275"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00003 -0.00008 0.06459"/>
      <geometry><box size="0.03628 0.19415 0.00225"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00003 -0.00008 0.06459"/>
      <geometry><box size="0.03628 0.19415 0.00225"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00013 -0.00006 0.06634"/>
      <geometry><box size="0.02870 0.18838 0.00125"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00013 -0.00006 0.06634"/>
      <geometry><box size="0.02870 0.18838 0.00125"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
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
      <origin rpy="0 0 0" xyz="0 0.01 0.02"/>
      <mass value="0.1"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/>
    </inertial>
    <collision>
      <origin rpy="0 0 0" xyz="0.00002 0.01439 0.00063"/>
      <geometry><box size="0.02286 0.02600 0.00300"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00002 0.01439 0.00063"/>
      <geometry><box size="0.02286 0.02600 0.00300"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00002 0.01409 0.00563"/>
      <geometry><box size="0.02291 0.02639 0.00700"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00002 0.01409 0.00563"/>
      <geometry><box size="0.02291 0.02639 0.00700"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00001 0.01363 0.01262"/>
      <geometry><box size="0.02296 0.02646 0.00700"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00001 0.01363 0.01262"/>
      <geometry><box size="0.02296 0.02646 0.00700"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00001 0.01317 0.01962"/>
      <geometry><box size="0.02297 0.02653 0.00700"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00001 0.01317 0.01962"/>
      <geometry><box size="0.02297 0.02653 0.00700"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00002 0.01221 0.02637"/>
      <geometry><box size="0.02249 0.02554 0.00650"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00002 0.01221 0.02637"/>
      <geometry><box size="0.02249 0.02554 0.00650"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00003 0.01096 0.03286"/>
      <geometry><box size="0.02179 0.02395 0.00650"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00003 0.01096 0.03286"/>
      <geometry><box size="0.02179 0.02395 0.00650"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00005 0.00991 0.03936"/>
      <geometry><box size="0.02108 0.02196 0.00650"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00005 0.00991 0.03936"/>
      <geometry><box size="0.02108 0.02196 0.00650"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00007 0.00886 0.04585"/>
      <geometry><box size="0.02038 0.01996 0.00650"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00007 0.00886 0.04585"/>
      <geometry><box size="0.02038 0.01996 0.00650"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00008 0.00783 0.05098"/>
      <geometry><box size="0.01967 0.01792 0.00375"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00008 0.00783 0.05098"/>
      <geometry><box size="0.01967 0.01792 0.00375"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00001 0.00725 0.05322"/>
      <geometry><box size="0.01590 0.01671 0.00075"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00001 0.00725 0.05322"/>
      <geometry><box size="0.01590 0.01671 0.00075"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00021 0.00714 0.05422"/>
      <geometry><box size="0.01381 0.01646 0.00125"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00021 0.00714 0.05422"/>
      <geometry><box size="0.01381 0.01646 0.00125"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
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
      <origin rpy="0 0 0" xyz="0 -0.01 0.02"/>
      <mass value="0.1"/>
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1"/>
    </inertial>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00002 -0.01439 0.00063"/>
      <geometry><box size="0.02286 0.02600 0.00300"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00002 -0.01439 0.00063"/>
      <geometry><box size="0.02286 0.02600 0.00300"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00002 -0.01409 0.00563"/>
      <geometry><box size="0.02291 0.02639 0.00700"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00002 -0.01409 0.00563"/>
      <geometry><box size="0.02291 0.02639 0.00700"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00001 -0.01363 0.01262"/>
      <geometry><box size="0.02296 0.02646 0.00700"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00001 -0.01363 0.01262"/>
      <geometry><box size="0.02296 0.02646 0.00700"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00001 -0.01317 0.01962"/>
      <geometry><box size="0.02297 0.02653 0.00700"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00001 -0.01317 0.01962"/>
      <geometry><box size="0.02297 0.02653 0.00700"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00002 -0.01221 0.02637"/>
      <geometry><box size="0.02249 0.02554 0.00650"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00002 -0.01221 0.02637"/>
      <geometry><box size="0.02249 0.02554 0.00650"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00003 -0.01096 0.03286"/>
      <geometry><box size="0.02179 0.02395 0.00650"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00003 -0.01096 0.03286"/>
      <geometry><box size="0.02179 0.02395 0.00650"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00005 -0.00991 0.03936"/>
      <geometry><box size="0.02108 0.02196 0.00650"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00005 -0.00991 0.03936"/>
      <geometry><box size="0.02108 0.02196 0.00650"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00007 -0.00886 0.04585"/>
      <geometry><box size="0.02038 0.01996 0.00650"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00007 -0.00886 0.04585"/>
      <geometry><box size="0.02038 0.01996 0.00650"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00008 -0.00783 0.05098"/>
      <geometry><box size="0.01967 0.01792 0.00375"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00008 -0.00783 0.05098"/>
      <geometry><box size="0.01967 0.01792 0.00375"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0.00001 -0.00725 0.05322"/>
      <geometry><box size="0.01590 0.01671 0.00075"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="0.00001 -0.00725 0.05322"/>
      <geometry><box size="0.01590 0.01671 0.00075"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="-0.00021 -0.00714 0.05422"/>
      <geometry><box size="0.01381 0.01646 0.00125"/></geometry>
    </collision>
    <visual>
      <origin rpy="0 0 0" xyz="-0.00021 -0.00714 0.05422"/>
      <geometry><box size="0.01381 0.01646 0.00125"/></geometry>
      <material name="grey"><color rgba="0.8 0.8 0.8 1"/></material>
    </visual>
  </link>

</robot>
