<?xml version="1.0"?>
<!-- Lynxmotion AL5D-like arm for SPMTLynxArm-v0, primitive shapes only.
     Dimensions (m): shoulder axis 0.067 above the table, upper arm 0.146, forearm 0.187, wrist
     pitch axis to the finger tips 0.095 (to the centre of a held 4.3 cm block 0.078; the tips end
     4.5 mm above its bottom face, so that the fingers clear the tower when the block is set down).
     Zero configuration: every link points straight up (+z); the pitch joints rotate about +y
     (positive = tilt toward +x). Servo mid-pulse (1500 us) is base 0, shoulder 0, elbow pi/2,
     wrist pi/2 (upper arm vertical, forearm horizontal, gripper pointing down).
     Effort (N m / N) and velocity (rad/s / m/s) limits are those of the hobby servos; the
     environment passes them to setJointMotorControl2 (PyBullet does not enforce them itself). -->
<robot name="lynx_al5d">
  <material name="black"><color rgba="0.12 0.12 0.13 1"/></material>
  <material name="alu"><color rgba="0.45 0.45 0.48 1"/></material>
  <material name="servo"><color rgba="0.2 0.2 0.22 1"/></material>
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.0225"/>
      <mass value="0.35"/>
      <inertia ixx="2.778e-04" ixy="0" ixz="0" iyy="2.778e-04" iyz="0" izz="4.375e-04"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.045"/></geometry>
      <material name="black"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.045"/></geometry>
    </collision>
  </link>
  <joint name="base_rotate" type="revolute">
    <parent link="base_link"/>
    <child link="turntable"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.570796" upper="1.570796" effort="0.6" velocity="5.2"/>
    <dynamics damping="0.02" friction="0.0"/>
  </joint>
  <link name="turntable">
    <inertial>
      <origin xyz="0 0 0.011"/>
      <mass value="0.08"/>
      <inertia ixx="4.146e-05" ixy="0" ixz="0" iyy="4.146e-05" iyz="0" izz="8.100e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.006" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.012"/></geometry>
      <material name="alu"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.006" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.012"/></geometry>
    </collision>
    <visual>
      <origin xyz="0 0 0.022" rpy="0 0 0"/>
      <geometry><box size="0.03 0.07 0.026"/></geometry>
      <material name="servo"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.022" rpy="0 0 0"/>
      <geometry><box size="0.03 0.07 0.026"/></geometry>
    </collision>
  </link>
  <joint name="shoulder" type="revolute">
    <parent link="turntable"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0.022" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.570796" upper="1.570796" effort="2.4" velocity="4.5"/>
    <dynamics damping="0.02" friction="0.0"/>
  </joint>
  <link name="upper_arm">
    <inertial>
      <origin xyz="0 0 0.073"/>
      <mass value="0.1"/>
      <inertia ixx="1.985e-04" ixy="0" ixz="0" iyy="1.828e-04" iyz="0" izz="2.604e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.073" rpy="0 0 0"/>
      <geometry><box size="0.025 0.05 0.146"/></geometry>
      <material name="alu"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.073" rpy="0 0 0"/>
      <geometry><box size="0.025 0.05 0.146"/></geometry>
    </collision>
  </link>
  <joint name="elbow" type="revolute">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0 0 0.146" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0.000000" upper="3.141593" effort="1.3" velocity="4.5"/>
    <dynamics damping="0.02" friction="0.0"/>
  </joint>
  <link name="forearm">
    <inertial>
      <origin xyz="0 0 0.0935"/>
      <mass value="0.08"/>
      <inertia ixx="2.413e-04" ixy="0" ixz="0" iyy="2.364e-04" iyz="0" izz="1.139e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0935" rpy="0 0 0"/>
      <geometry><box size="0.022 0.035 0.187"/></geometry>
      <material name="alu"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0935" rpy="0 0 0"/>
      <geometry><box size="0.022 0.035 0.187"/></geometry>
    </collision>
  </link>
  <joint name="wrist" type="revolute">
    <parent link="forearm"/>
    <child link="wrist_link"/>
    <origin xyz="0 0 0.187" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0.000000" upper="3.141593" effort="0.95" velocity="5.2"/>
    <dynamics damping="0.02" friction="0.0"/>
  </joint>
  <link name="wrist_link">
    <inertial>
      <origin xyz="0 0 0.015"/>
      <mass value="0.04"/>
      <inertia ixx="8.333e-06" ixy="0" ixz="0" iyy="6.000e-06" iyz="0" izz="8.333e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.015" rpy="0 0 0"/>
      <geometry><box size="0.03 0.04 0.03"/></geometry>
      <material name="servo"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.015" rpy="0 0 0"/>
      <geometry><box size="0.03 0.04 0.03"/></geometry>
    </collision>
  </link>
  <joint name="wrist_rotate" type="revolute">
    <parent link="wrist_link"/>
    <child link="palm"/>
    <origin xyz="0 0 0.03" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.570796" upper="1.570796" effort="0.5" velocity="5.2"/>
    <dynamics damping="0.02" friction="0.0"/>
  </joint>
  <link name="palm">
    <inertial>
      <origin xyz="0 0 0.0125"/>
      <mass value="0.06"/>
      <inertia ixx="3.512e-05" ixy="0" ixz="0" iyy="7.625e-06" iyz="0" izz="3.650e-05"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0125" rpy="0 0 0"/>
      <geometry><box size="0.03 0.08 0.025"/></geometry>
      <material name="black"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0125" rpy="0 0 0"/>
      <geometry><box size="0.03 0.08 0.025"/></geometry>
    </collision>
  </link>
  <joint name="finger_left" type="prismatic">
    <parent link="palm"/>
    <child link="finger_left"/>
    <origin xyz="0 0 0.025" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0.010000" upper="0.035000" effort="5.0" velocity="0.1"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="finger_left">
    <inertial>
      <origin xyz="0 0.004 0.02"/>
      <mass value="0.01"/>
      <inertia ixx="1.387e-06" ixy="0" ixz="0" iyy="1.521e-06" iyz="0" izz="2.408e-07"/>
    </inertial>
    <visual>
      <origin xyz="0 0.004 0.02" rpy="0 0 0"/>
      <geometry><box size="0.015 0.008 0.040"/></geometry>
      <material name="alu"/>
    </visual>
    <collision>
      <origin xyz="0 0.004 0.02" rpy="0 0 0"/>
      <geometry><box size="0.015 0.008 0.040"/></geometry>
    </collision>
  </link>
  <joint name="finger_right" type="prismatic">
    <parent link="palm"/>
    <child link="finger_right"/>
    <origin xyz="0 0 0.025" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.010000" upper="0.035000" effort="5.0" velocity="0.1"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <link name="finger_right">
    <inertial>
      <origin xyz="0 -0.004 0.02"/>
      <mass value="0.01"/>
      <inertia ixx="1.387e-06" ixy="0" ixz="0" iyy="1.521e-06" iyz="0" izz="2.408e-07"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.004 0.02" rpy="0 0 0"/>
      <geometry><box size="0.015 0.008 0.040"/></geometry>
      <material name="alu"/>
    </visual>
    <collision>
      <origin xyz="0 -0.004 0.02" rpy="0 0 0"/>
      <geometry><box size="0.015 0.008 0.040"/></geometry>
    </collision>
  </link>
  <joint name="grip_site_joint" type="fixed">
    <parent link="palm"/>
    <child link="grip_site"/>
    <origin xyz="0 0 0.048" rpy="0 0 0"/>
  </joint>
  <link name="grip_site">
    <inertial>
      <origin xyz="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1.000e-08" ixy="0" ixz="0" iyy="1.000e-08" iyz="0" izz="1.000e-08"/>
    </inertial>
  </link>
</robot>
