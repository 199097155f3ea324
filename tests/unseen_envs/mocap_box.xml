<!-- A scene ghvae has never seen: a free-joint box on a table, a two-finger gripper (itself a free
     body) welded to a mocap target. Nothing in it is named the way ghvae's own environments are. -->
<mujoco model="mocap-box">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="pyramidal"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="64" offheight="64"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.45 0.45 0.45" specular="0.05 0.05 0.05"/>
  </visual>
  <worldbody>
    <light name="key" directional="true" castshadow="false" pos="0 0 2" dir="0.2 0.3 -1"/>
    <camera name="overview" pos="0 -0.5 0.6" xyaxes="1 0 0 0 0.77 0.64" fovy="40"/>
    <geom name="ground" type="plane" pos="0 0 -0.45" size="2 2 0.1" rgba="0.3 0.32 0.35 1"/>
    <body name="desk" pos="0 0 -0.02">
      <geom name="desk_top" type="box" size="0.22 0.22 0.02" rgba="0.7 0.62 0.5 1"
            friction="0.9 0.02 0.001"/>
    </body>
    <body name="crate" pos="0 0 0.03">
      <freejoint name="crate"/>
      <inertial pos="0 0 0" mass="0.1" diaginertia="4e-5 4e-5 4e-5"/>
      <geom name="crate" type="box" size="0.03 0.03 0.03" rgba="0.9 0.2 0.15 1"
            friction="0.8 0.02 0.001"/>
    </body>
    <body name="target" mocap="true" pos="0 0 0.15"/>
    <body name="claw" pos="0 0 0.15" gravcomp="1">
      <freejoint name="claw"/>
      <inertial pos="0 0 0.06" mass="0.5" diaginertia="1e-3 1e-3 1e-3"/>
      <geom name="palm" type="box" pos="0 0 0.062" size="0.05 0.014 0.008" rgba="0.75 0.75 0.78 1"/>
      <geom name="wrist" type="cylinder" pos="0 0 0.12" size="0.012 0.05" rgba="0.75 0.75 0.78 1"
            contype="0" conaffinity="0"/>
      <body name="claw_left" gravcomp="1">
        <joint name="claw_left" type="slide" axis="1 0 0" range="0 0.035" damping="1"/>
        <inertial pos="0.006 0 0.03" mass="0.05" diaginertia="2e-5 2e-5 2e-5"/>
        <geom type="box" pos="0.006 0 0.03" size="0.006 0.012 0.028" rgba="0.25 0.25 0.28 1"
              friction="1.2 0.02 0.001"/>
      </body>
      <body name="claw_right" gravcomp="1">
        <joint name="claw_right" type="slide" axis="-1 0 0" range="0 0.035" damping="1"/>
        <inertial pos="-0.006 0 0.03" mass="0.05" diaginertia="2e-5 2e-5 2e-5"/>
        <geom type="box" pos="-0.006 0 0.03" size="0.006 0.012 0.028" rgba="0.25 0.25 0.28 1"
              friction="1.2 0.02 0.001"/>
      </body>
    </body>
  </worldbody>
  <equality>
    <weld body1="target" body2="claw" solref="0.01 1"/>
  </equality>
  <actuator>
    <position name="claw_left" joint="claw_left" kp="60" kv="2" ctrlrange="0 0.035"/>
    <position name="claw_right" joint="claw_right" kp="60" kv="2" ctrlrange="0 0.035"/>
  </actuator>
</mujoco>
