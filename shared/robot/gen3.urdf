<?xml version="1.0"?>
<robot name="kinova_gen3">
  <mujoco><compiler discardvisual="true" fusestatic="false" balanceinertia="true"/></mujoco>
  <link name="base_link">
    <inertial><origin xyz="0.0 0.0 0.078215" rpy="0 0 0"/><mass value="1.697"/><inertia ixx="0.00452114" ixy="0" ixz="0" iyy="0.00452114" iyz="0" izz="0.00212125"/></inertial>
    <visual><origin xyz="0.0 0.0 0.078215" rpy="0.0 0.0 0.0"/><geometry><cylinder radius="0.05" length="0.10643"/></geometry></visual>
    <collision><origin xyz="0.0 0.0 0.078215" rpy="0.0 0.0 0.0"/><geometry><cylinder radius="0.05" length="0.10643"/></geometry></collision>
    <visual><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.0525"/></geometry></visual>
    <collision><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.0525"/></geometry></collision>
  </link>
  <link name="shoulder_link">
    <inertial><origin xyz="0.0 0.0026875 -0.06419" rpy="0 0 0"/><mass value="1.377"/><inertia ixx="0.00259166" ixy="0" ixz="0" iyy="0.00259166" iyz="0" izz="0.00139421"/></inertial>
    <visual><origin xyz="0.0 0.0026875 -0.06419" rpy="0.0 3.099749199391242 1.5707963267948966"/><geometry><cylinder radius="0.045" length="0.0834925"/></geometry></visual>
    <collision><origin xyz="0.0 0.0026875 -0.06419" rpy="0.0 3.099749199391242 1.5707963267948966"/><geometry><cylinder radius="0.045" length="0.0834925"/></geometry></collision>
    <visual><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.04725"/></geometry></visual>
    <collision><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.04725"/></geometry></collision>
  </link>
  <link name="half_arm_1_link">
    <inertial><origin xyz="0.0 -0.10519 -0.0031875" rpy="0 0 0"/><mass value="1.164"/><inertia ixx="0.00488641" ixy="0" ixz="0" iyy="0.00488641" iyz="0" izz="0.00117855"/></inertial>
    <visual><origin xyz="0.0 -0.10519 -0.0031875" rpy="0.0 1.6010893671768807 -1.5707963267948966"/><geometry><cylinder radius="0.045" length="0.165477"/></geometry></visual>
    <collision><origin xyz="0.0 -0.10519 -0.0031875" rpy="0.0 1.6010893671768807 -1.5707963267948966"/><geometry><cylinder radius="0.045" length="0.165477"/></geometry></collision>
    <visual><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.04725"/></geometry></visual>
    <collision><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.04725"/></geometry></collision>
  </link>
  <link name="half_arm_2_link">
    <inertial><origin xyz="0.0 0.0031875 -0.10519" rpy="0 0 0"/><mass value="1.164"/><inertia ixx="0.00476274" ixy="0" ixz="0" iyy="0.00476274" iyz="0" izz="0.0009312"/></inertial>
    <visual><origin xyz="0.0 0.0031875 -0.10519" rpy="0.0 3.1112996132078092 1.5707963267948966"/><geometry><cylinder radius="0.04" length="0.170477"/></geometry></visual>
    <collision><origin xyz="0.0 0.0031875 -0.10519" rpy="0.0 3.1112996132078092 1.5707963267948966"/><geometry><cylinder radius="0.04" length="0.170477"/></geometry></collision>
    <visual><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.042"/></geometry></visual>
    <collision><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.042"/></geometry></collision>
  </link>
  <link name="forearm_link">
    <inertial><origin xyz="0.0 -0.104215 -0.0031875" rpy="0 0 0"/><mass value="0.93"/><inertia ixx="0.00374199" ixy="0" ixz="0" iyy="0.00374199" iyz="0" izz="0.000744"/></inertial>
    <visual><origin xyz="0.0 -0.104215 -0.0031875" rpy="0.0 1.6013726027402113 -1.5707963267948966"/><geometry><cylinder radius="0.04" length="0.168527"/></geometry></visual>
    <collision><origin xyz="0.0 -0.104215 -0.0031875" rpy="0.0 1.6013726027402113 -1.5707963267948966"/><geometry><cylinder radius="0.04" length="0.168527"/></geometry></collision>
    <visual><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.042"/></geometry></visual>
    <collision><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.042"/></geometry></collision>
  </link>
  <link name="spherical_wrist_1_link">
    <inertial><origin xyz="0.0 8.7525e-05 -0.052965" rpy="0 0 0"/><mass value="0.678"/><inertia ixx="0.000841635" ixy="0" ixz="0" iyy="0.000841635" iyz="0" izz="0.000415275"/></inertial>
    <visual><origin xyz="0.0 8.7525e-05 -0.052965" rpy="0.0 3.139940148721867 1.5707963267948966"/><geometry><cylinder radius="0.035" length="0.0709301"/></geometry></visual>
    <collision><origin xyz="0.0 8.7525e-05 -0.052965" rpy="0.0 3.139940148721867 1.5707963267948966"/><geometry><cylinder radius="0.035" length="0.0709301"/></geometry></collision>
    <visual><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.03675"/></geometry></visual>
    <collision><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.03675"/></geometry></collision>
  </link>
  <link name="spherical_wrist_2_link">
    <inertial><origin xyz="0.0 -0.052965 -8.7525e-05" rpy="0 0 0"/><mass value="0.678"/><inertia ixx="0.000841635" ixy="0" ixz="0" iyy="0.000841635" iyz="0" izz="0.000415275"/></inertial>
    <visual><origin xyz="0.0 -0.052965 -8.7525e-05" rpy="0.0 1.5724488316628227 -1.5707963267948966"/><geometry><cylinder radius="0.035" length="0.0709301"/></geometry></visual>
    <collision><origin xyz="0.0 -0.052965 -8.7525e-05" rpy="0.0 1.5724488316628227 -1.5707963267948966"/><geometry><cylinder radius="0.035" length="0.0709301"/></geometry></collision>
    <visual><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.03675"/></geometry></visual>
    <collision><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.03675"/></geometry></collision>
  </link>
  <link name="bracelet_link">
    <inertial><origin xyz="0.0 0.0 -0.0307625" rpy="0 0 0"/><mass value="0.5"/><inertia ixx="0.000310847" ixy="0" ixz="0" iyy="0.000310847" iyz="0" izz="0.00030625"/></inertial>
    <visual><origin xyz="0.0 0.0 -0.0307625" rpy="0.0 3.141592653589793 0.0"/><geometry><cylinder radius="0.035" length="0.026525"/></geometry></visual>
    <collision><origin xyz="0.0 0.0 -0.0307625" rpy="0.0 3.141592653589793 0.0"/><geometry><cylinder radius="0.035" length="0.026525"/></geometry></collision>
    <visual><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.03675"/></geometry></visual>
    <collision><origin xyz="0.0 0.0 0.0" rpy="0 0 0"/><geometry><sphere radius="0.03675"/></geometry></collision>
  </link>
  <joint name="joint_1" type="revolute">
    <parent link="base_link"/><child link="shoulder_link"/>
    <origin xyz="0.0 0.0 0.15643" rpy="3.141592653589793 0.0 0.0"/><axis xyz="0 0 1"/>
    <limit lower="-100" upper="100" effort="39" velocity="1.3963"/>
  </joint>
  <joint name="joint_2" type="revolute">
    <parent link="shoulder_link"/><child link="half_arm_1_link"/>
    <origin xyz="0.0 0.005375 -0.12838" rpy="1.5707963267948966 0.0 0.0"/><axis xyz="0 0 1"/>
    <limit lower="-2.24" upper="2.24" effort="39" velocity="1.3963"/>
  </joint>
  <joint name="joint_3" type="revolute">
    <parent link="half_arm_1_link"/><child link="half_arm_2_link"/>
    <origin xyz="0.0 -0.21038 -0.006375" rpy="-1.5707963267948966 0.0 0.0"/><axis xyz="0 0 1"/>
    <limit lower="-100" upper="100" effort="39" velocity="1.3963"/>
  </joint>
  <joint name="joint_4" type="revolute">
    <parent link="half_arm_2_link"/><child link="forearm_link"/>
    <origin xyz="0.0 0.006375 -0.21038" rpy="1.5707963267948966 0.0 0.0"/><axis xyz="0 0 1"/>
    <limit lower="-2.57" upper="2.57" effort="39" velocity="1.3963"/>
  </joint>
  <joint name="joint_5" type="revolute">
    <parent link="forearm_link"/><child link="spherical_wrist_1_link"/>
    <origin xyz="0.0 -0.20843 -0.006375" rpy="-1.5707963267948966 0.0 0.0"/><axis xyz="0 0 1"/>
    <limit lower="-100" upper="100" effort="9" velocity="1.2218"/>
  </joint>
  <joint name="joint_6" type="revolute">
    <parent link="spherical_wrist_1_link"/><child link="spherical_wrist_2_link"/>
    <origin xyz="0.0 0.00017505 -0.10593" rpy="1.5707963267948966 0.0 0.0"/><axis xyz="0 0 1"/>
    <limit lower="-2.09" upper="2.09" effort="9" velocity="1.2218"/>
  </joint>
  <joint name="joint_7" type="revolute">
    <parent link="spherical_wrist_2_link"/><child link="bracelet_link"/>
    <origin xyz="0.0 -0.10593 -0.00017505" rpy="-1.5707963267948966 0.0 0.0"/><axis xyz="0 0 1"/>
    <limit lower="-100" upper="100" effort="9" velocity="1.2218"/>
  </joint>
  <link name="end_effector_link">
    <inertial><origin xyz="0.0 0.0 0.0375" rpy="0 0 0"/><mass value="0.925"/><inertia ixx="0.000803594" ixy="0" ixz="0" iyy="0.000803594" iyz="0" izz="0.00074"/></inertial>
    <visual><origin xyz="0.0 0.0 0.02" rpy="0.0 0.0 0.0"/><geometry><cylinder radius="0.04" length="0.04"/></geometry></visual>
    <collision><origin xyz="0.0 0.0 0.02" rpy="0.0 0.0 0.0"/><geometry><cylinder radius="0.04" length="0.04"/></geometry></collision>
    <visual><origin xyz="0.0 0.0 0.0625" rpy="0 0 0"/><geometry><box size="0.03 0.115 0.025"/></geometry></visual>
    <collision><origin xyz="0.0 0.0 0.0625" rpy="0 0 0"/><geometry><box size="0.03 0.115 0.025"/></geometry></collision>
  </link>
  <joint name="flange_joint" type="fixed">
    <parent link="bracelet_link"/><child link="end_effector_link"/>
    <origin xyz="0.0 0.0 -0.061525" rpy="3.141592653589793 0.0 0.0"/>
  </joint>
  <link name="left_finger_link">
    <inertial><origin xyz="0.0 0.01 0.025" rpy="0 0 0"/><mass value="0.05"/><inertia ixx="1e-05" ixy="0" ixz="0" iyy="1e-05" iyz="0" izz="1e-05"/></inertial>
    <visual><origin xyz="0.0 0.01 0.025" rpy="0 0 0"/><geometry><box size="0.022 0.02 0.05"/></geometry></visual>
    <collision><origin xyz="0.0 0.01 0.025" rpy="0 0 0"/><geometry><box size="0.022 0.02 0.05"/></geometry></collision>
  </link>
  <joint name="left_finger_joint" type="prismatic">
    <parent link="end_effector_link"/><child link="left_finger_link"/>
    <origin xyz="0 0 0.075" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="0" upper="0.0425" effort="100" velocity="0.15"/>
  </joint>
  <link name="right_finger_link">
    <inertial><origin xyz="0.0 -0.01 0.025" rpy="0 0 0"/><mass value="0.05"/><inertia ixx="1e-05" ixy="0" ixz="0" iyy="1e-05" iyz="0" izz="1e-05"/></inertial>
    <visual><origin xyz="0.0 -0.01 0.025" rpy="0 0 0"/><geometry><box size="0.022 0.02 0.05"/></geometry></visual>
    <collision><origin xyz="0.0 -0.01 0.025" rpy="0 0 0"/><geometry><box size="0.022 0.02 0.05"/></geometry></collision>
  </link>
  <joint name="right_finger_joint" type="prismatic">
    <parent link="end_effector_link"/><child link="right_finger_link"/>
    <origin xyz="0 0 0.075" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.0425" effort="100" velocity="0.15"/>
  </joint>
  <link name="tool_frame"/>
  <joint name="tool_frame_joint" type="fixed">
    <parent link="end_effector_link"/><child link="tool_frame"/>
    <origin xyz="0 0 0.105" rpy="0 0 0"/>
  </joint>
</robot>
