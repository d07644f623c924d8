<!-- Square arena: floor plane and four walls. The scene builder scales
     the walls to the task's half-width. Walls only collide with bumpers. -->
<mujoco model="arena">
  <compiler angle="radian"/>
  <option timestep="0.01" integrator="implicitfast" jacobian="sparse"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256"
             rgb1="0.85 0.85 0.85" rgb2="0.75 0.75 0.75"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light name="sun" pos="0 0 6" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="2 2 0.1" material="grid"
          contype="1" conaffinity="0" condim="3" friction="1.0 0.005 0.0001"/>
    <geom name="wall_px" type="box" size="0.05 2.05 0.1" pos="2.05 0 0.1"
          contype="0" conaffinity="2" rgba="0.4 0.4 0.45 1"/>
    <geom name="wall_nx" type="box" size="0.05 2.05 0.1" pos="-2.05 0 0.1"
          contype="0" conaffinity="2" rgba="0.4 0.4 0.45 1"/>
    <geom name="wall_py" type="box" size="2.05 0.05 0.1" pos="0 2.05 0.1"
          contype="0" conaffinity="2" rgba="0.4 0.4 0.45 1"/>
    <geom name="wall_ny" type="box" size="2.05 0.05 0.1" pos="0 -2.05 0.1"
          contype="0" conaffinity="2" rgba="0.4 0.4 0.45 1"/>
    <camera name="top" pos="0 0 6.5" xyaxes="1 0 0 0 1 0" fovy="45"/>
  </worldbody>
</mujoco>
