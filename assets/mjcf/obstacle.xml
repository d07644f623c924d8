<!-- Static obstacle: occludes sensor rays (geom group 2) and blocks robots
     (a wall for bumpers). -->
<mujoco model="obstacle">
  <worldbody>
    <body name="obstacle" pos="0 0 0">
      <geom name="obstacle" type="box" size="0.15 0.15 0.3" pos="0 0 0.3"
            contype="0" conaffinity="2" group="2" rgba="0.35 0.3 0.3 1"/>
    </body>
  </worldbody>
</mujoco>
