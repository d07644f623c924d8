<!-- Landmark: a flat visual disc a robot should occupy. Mocap, no collision. -->
<mujoco model="landmark">
  <worldbody>
    <body name="landmark" mocap="true" pos="0 0 0.002">
      <geom name="landmark" type="cylinder" size="0.1 0.002" contype="0"
            conaffinity="0" rgba="0.2 0.8 0.2 0.6"/>
    </body>
  </worldbody>
</mujoco>
