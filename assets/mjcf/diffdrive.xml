<!-- Differential-drive robot: free chassis, two driven hinge wheels with
     velocity actuators, front and rear passive ball casters, and a bumper.

     Collision groups (contype/conaffinity bits):
       bit 0 (1): floor      <-> wheels, casters
       bit 1 (2): walls      <-> bumpers
     Bumper-bumper contacts are explicit <pair>s added by the scene builder,
     with margin 0 and a gap equal to the sensing range, so MuJoCo reports
     their distance before they touch without applying any force.
     Wheels and casters are spheres: MJX collides sphere-plane far faster
     than cylinder-plane.

     Chosen so that MJX and the C engine integrate the same dynamics
     (tests/test_physics.py measures the agreement):
     - The wheel motors are DC motors: torque = kv (ctrl - speed), no
       forcerange (stall torque 0.2 N m at the 10 rad/s drive command).
       With implicitfast the C engine drops the velocity derivative of a
       force-clamped actuator and MJX keeps it, so a clamped servo (kv 0.5,
       forcerange 0.2) spun the wheels up ~10x slower in MJX: 5 cm apart
       after 1 s of random driving.
     - A battery ahead of the axle puts the centre of mass 2 cm forward, so
       the robot stands on its wheels and the front caster; the rear caster
       sits 3 mm up and only catches a backward pitch. Balanced on the axle
       with four coplanar contacts the chassis rocked between the casters on
       every torque reversal, and each backend resolved that chatter its own
       way. -->
<mujoco model="diffdrive">
  <compiler angle="radian"/>
  <option timestep="0.01" integrator="implicitfast" jacobian="sparse"/>
  <default>
    <default class="wheel">
      <joint type="hinge" axis="0 1 0" damping="0.0005" armature="0.0005"/>
      <geom type="sphere" size="0.04" mass="0.05" friction="1.0 0.005 0.0001"
            contype="0" conaffinity="1" condim="3" rgba="0.15 0.15 0.15 1"/>
    </default>
    <default class="caster">
      <!-- a passive ball caster: frictionless point contact -->
      <geom type="sphere" size="0.015" mass="0.01" contype="0" conaffinity="1"
            condim="1" priority="1" rgba="0.6 0.6 0.6 1"/>
    </default>
  </default>
  <worldbody>
    <body name="robot" pos="0 0 0.045">
      <freejoint name="root"/>
      <geom name="chassis" type="box" size="0.09 0.07 0.025" mass="0.6"
            contype="0" conaffinity="0" rgba="0.8 0.3 0.3 1"/>
      <geom name="battery" type="box" size="0.025 0.04 0.01" pos="0.055 0 -0.005"
            mass="0.4" contype="0" conaffinity="0" rgba="0.2 0.2 0.2 1"/>
      <geom name="heading" type="box" size="0.02 0.02 0.005" pos="0.07 0 0.03"
            mass="0" contype="0" conaffinity="0" rgba="1 1 1 1"/>
      <geom name="bumper" type="sphere" size="0.12" mass="0" contype="2"
            conaffinity="0" condim="3" friction="0.3 0.005 0.0001"
            rgba="0.8 0.3 0.3 0.12" group="3"/>
      <site name="center" pos="0 0 0" size="0.01"/>
      <camera name="onboard" pos="0.1 0 0.05" xyaxes="0 -1 0 0.3 0 1"/>
      <body name="wheel_left" pos="0 0.09 -0.005">
        <joint name="wheel_left" class="wheel"/>
        <geom name="wheel_left" class="wheel"/>
      </body>
      <body name="wheel_right" pos="0 -0.09 -0.005">
        <joint name="wheel_right" class="wheel"/>
        <geom name="wheel_right" class="wheel"/>
      </body>
      <geom name="caster_front" class="caster" pos="0.075 0 -0.03"/>
      <geom name="caster_rear" class="caster" pos="-0.075 0 -0.027"/>
    </body>
  </worldbody>
  <actuator>
    <!-- ctrl is a wheel speed in rad/s -->
    <velocity name="wheel_left" joint="wheel_left" kv="0.02" ctrlrange="-15 15"/>
    <velocity name="wheel_right" joint="wheel_right" kv="0.02" ctrlrange="-15 15"/>
  </actuator>
</mujoco>
