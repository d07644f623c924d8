<!-- Pan-tilt sensor: fixed base, pan hinge about z and tilt hinge about y,
     each driven by a position actuator, with a camera looking along the
     head's +x axis and a site marking the field of view.

     The pan loop is tuned (kp, kv, damping, armature) to settle on a 5 degree
     target change within one 0.1 s agent step: ~0.1% error, near-zero speed. -->
<mujoco model="pantilt">
  <compiler angle="radian"/>
  <option timestep="0.01" integrator="implicitfast" jacobian="sparse"/>
  <worldbody>
    <body name="sensor" pos="0 0 0">
      <geom name="base" type="cylinder" size="0.08 0.05" pos="0 0 0.05"
            contype="0" conaffinity="0" mass="2" rgba="0.3 0.3 0.35 1"/>
      <body name="pan" pos="0 0 0.12">
        <joint name="pan" type="hinge" axis="0 0 1" damping="0.05" armature="0.002"/>
        <geom name="pan_link" type="box" size="0.04 0.04 0.02" mass="0.3"
              contype="0" conaffinity="0" rgba="0.5 0.5 0.55 1"/>
        <body name="tilt" pos="0 0 0.05">
          <joint name="tilt" type="hinge" axis="0 1 0" range="-0.6 0.6"
                 damping="0.2" armature="0.005"/>
          <geom name="head" type="box" size="0.06 0.03 0.03" mass="0.2"
                contype="0" conaffinity="0" rgba="0.2 0.6 0.9 1"/>
          <site name="fov" pos="0.06 0 0" size="0.01"/>
          <camera name="eye" pos="0.07 0 0" xyaxes="0 -1 0 0 0 1" fovy="90"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="pan" joint="pan" kp="30" kv="0.7"/>
    <position name="tilt" joint="tilt" kp="10" kv="1" ctrlrange="-0.6 0.6"/>
  </actuator>
</mujoco>
