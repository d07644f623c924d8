<!-- Food item for the foraging task: a mocap box whose height the renderer
     reads as its level; no collision (LOAD is a task rule). -->
<mujoco model="food">
  <worldbody>
    <body name="food" mocap="true" pos="0 0 0.03">
      <geom name="food" type="box" size="0.05 0.05 0.03" contype="0"
            conaffinity="0" rgba="0.9 0.8 0.1 1"/>
    </body>
  </worldbody>
</mujoco>
