<mujoco model="narrow">
  <!-- pathmod built-in scene: Narrow (Consuegra et al., section 3.2). Units: metres. -->
  <option gravity="0 0 0"/>
  <custom>
    <text name="pathmod_agent" data="agent"/>
    <numeric name="pathmod_bounds" data="-2 -3 -1.5 24 3 2.5"/>
    <numeric name="pathmod_start" data="0 0 0 1 0 0 0"/>
    <numeric name="pathmod_goal" data="22.5 0 0.95 1 0 0 0"/>
  </custom>
  <worldbody>
    <light pos="4 0 10" dir="0 0 -1"/>
    <geom name="plate_low" type="box" pos="1.9 0 -0.5" size="5.9 4 0.1" rgba="0.6 0.6 0.65 0.5"/>
    <geom name="plate_high" type="box" pos="1.9 0 0.5" size="5.9 4 0.1" rgba="0.6 0.6 0.65 0.5"/>
    <body name="agent">
      <freejoint name="agent_free"/>
      <geom name="agent_box" type="box" size="0.4 0.3 0.2" rgba="0.2 0.4 0.9 1"/>
    </body>
  </worldbody>
</mujoco>
