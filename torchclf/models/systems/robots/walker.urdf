<?xml version="1.0"?>
<!--
  The miniature six-legged walking robot of Chlebek & Hanebeck (Fig. 1) as a planar model.
  Units are centimetres and radians. World X is lateral (across the tunnel), world Y points
  along the path, Z up.
  - lateral: prismatic joint, the state's x (cm).
  - yaw: revolute joint about -Z, the state's heading phi (rad); phi > 0 turns the body's
    forward axis (+Y) towards +X, matching x_{k+1} = x_k + sin(phi_k + u_k).
  - sensor: the distance sensor's mount (at the body centre here; torchclf.systems.walker_urdf
    moves it).
  - leg_*: the six leg tips, the footprint. Their lateral half-width is 5 cm, so at phi = 0 the
    footprint touches a wall at 17 cm exactly when the centre is at the paper's crash limit of 12 cm.
-->
<robot name="walker">
  <link name="world"/>
  <link name="slider"/>
  <link name="body"/>
  <link name="sensor"/>
  <link name="leg_front_left"/>
  <link name="leg_middle_left"/>
  <link name="leg_rear_left"/>
  <link name="leg_front_right"/>
  <link name="leg_middle_right"/>
  <link name="leg_rear_right"/>

  <joint name="lateral" type="prismatic">
    <parent link="world"/>
    <child link="slider"/>
    <axis xyz="1 0 0"/>
    <limit lower="-100" upper="100" effort="1" velocity="1"/>
  </joint>
  <joint name="yaw" type="revolute">
    <parent link="slider"/>
    <child link="body"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-3.15" upper="3.15" effort="1" velocity="1"/>
  </joint>
  <joint name="sensor_mount" type="fixed">
    <parent link="body"/>
    <child link="sensor"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <joint name="hip_front_left" type="fixed">
    <parent link="body"/><child link="leg_front_left"/><origin xyz="-5 4 0"/>
  </joint>
  <joint name="hip_middle_left" type="fixed">
    <parent link="body"/><child link="leg_middle_left"/><origin xyz="-5 0 0"/>
  </joint>
  <joint name="hip_rear_left" type="fixed">
    <parent link="body"/><child link="leg_rear_left"/><origin xyz="-5 -4 0"/>
  </joint>
  <joint name="hip_front_right" type="fixed">
    <parent link="body"/><child link="leg_front_right"/><origin xyz="5 4 0"/>
  </joint>
  <joint name="hip_middle_right" type="fixed">
    <parent link="body"/><child link="leg_middle_right"/><origin xyz="5 0 0"/>
  </joint>
  <joint name="hip_rear_right" type="fixed">
    <parent link="body"/><child link="leg_rear_right"/><origin xyz="5 -4 0"/>
  </joint>
</robot>
