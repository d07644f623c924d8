<!-- Moving target for the coverage task: a mocap ball moved by the task's
     goal-navigation model, no collision. -->
<mujoco model="target">
  <worldbody>
    <body name="target" mocap="true" pos="0 0 0.1">
      <geom name="target" type="sphere" size="0.06" contype="0" conaffinity="0"
            rgba="1.0 0.55 0.0 1"/>
    </body>
  </worldbody>
</mujoco>
