<mujoco model="walls">
  <!-- pathmod built-in scene: Walls (section 3.3): five walls, one 0.42 m window each, 0.3 m cube. -->
  <option gravity="0 0 0"/>
  <custom>
    <text name="pathmod_agent" data="agent"/>
    <numeric name="pathmod_bounds" data="-0.5 -1 -1 16.5 1 1"/>
    <numeric name="pathmod_start" data="0 0 0 1 0 0 0"/>
    <numeric name="pathmod_goal" data="16 0 0 1 0 0 0"/>
  </custom>
  <worldbody>
    <light pos="8 0 10" dir="0 0 -1"/>
    <geom name="wall0_top" type="box" pos="2.5 0 0.755" size="0.1 1.2 0.445" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall0_bottom" type="box" pos="2.5 0 -0.655" size="0.1 1.2 0.545" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall0_left" type="box" pos="2.5 -0.555 0.1" size="0.1 0.645 0.21" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall0_right" type="box" pos="2.5 0.855 0.1" size="0.1 0.345 0.21" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall1_top" type="box" pos="5.5 0 0.845" size="0.1 1.2 0.355" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall1_bottom" type="box" pos="5.5 0 -0.565" size="0.1 1.2 0.635" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall1_left" type="box" pos="5.5 -0.805 0.28" size="0.1 0.395 0.21" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall1_right" type="box" pos="5.5 0.605 0.28" size="0.1 0.595 0.21" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall2_top" type="box" pos="8.5 0 0.555" size="0.1 1.2 0.645" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall2_bottom" type="box" pos="8.5 0 -0.855" size="0.1 1.2 0.345" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall2_left" type="box" pos="8.5 -0.645 -0.3" size="0.1 0.555 0.21" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall2_right" type="box" pos="8.5 0.765 -0.3" size="0.1 0.435 0.21" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall3_top" type="box" pos="11.5 0 0.665" size="0.1 1.2 0.535" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall3_bottom" type="box" pos="11.5 0 -0.745" size="0.1 1.2 0.455" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall3_left" type="box" pos="11.5 -0.865 -0.08" size="0.1 0.335 0.21" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall3_right" type="box" pos="11.5 0.545 -0.08" size="0.1 0.655 0.21" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall4_top" type="box" pos="14.5 0 0.815" size="0.1 1.2 0.385" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall4_bottom" type="box" pos="14.5 0 -0.595" size="0.1 1.2 0.605" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall4_left" type="box" pos="14.5 -0.58 0.22" size="0.1 0.62 0.21" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall4_right" type="box" pos="14.5 0.83 0.22" size="0.1 0.37 0.21" rgba="0.7 0.6 0.5 0.6"/>
    <body name="agent">
      <freejoint name="agent_free"/>
      <geom name="agent_cube" type="box" size="0.15 0.15 0.15" rgba="0.2 0.4 0.9 1"/>
    </body>
  </worldbody>
</mujoco>
