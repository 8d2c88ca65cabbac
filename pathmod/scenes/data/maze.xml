<mujoco model="maze">
  <!-- pathmod built-in scene: a serpentine maze of 0.5 m corridors (walls 0.1 m thick) for a
       0.3 m cube; five rows joined by U-turns at alternating ends. Units: metres. -->
  <option gravity="0 0 0"/>
  <custom>
    <text name="pathmod_agent" data="agent"/>
    <numeric name="pathmod_bounds" data="0 0 -0.05 3 3 0.05"/>
    <numeric name="pathmod_start" data="0.3 0.3 0 1 0 0 0"/>
    <numeric name="pathmod_goal" data="0.3 2.7 0 1 0 0 0"/>
  </custom>
  <worldbody>
    <light pos="1.5 1.5 5" dir="0 0 -1"/>
    <geom name="outer_south" type="box" pos="1.5 -0.1 0" size="1.55 0.05 0.5" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="outer_north" type="box" pos="1.5 3.1 0" size="1.55 0.05 0.5" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="outer_west" type="box" pos="-0.1 1.5 0" size="0.05 1.55 0.5" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="outer_east" type="box" pos="3.1 1.5 0" size="0.05 1.55 0.5" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall0" type="box" pos="1.175 0.6 0" size="1.225 0.05 0.5" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall1" type="box" pos="1.825 1.2 0" size="1.225 0.05 0.5" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall2" type="box" pos="1.175 1.8 0" size="1.225 0.05 0.5" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall3" type="box" pos="1.825 2.4 0" size="1.225 0.05 0.5" rgba="0.7 0.6 0.5 0.6"/>
    <body name="agent">
      <freejoint name="agent_free"/>
      <geom name="agent_cube" type="box" size="0.15 0.15 0.15" rgba="0.2 0.4 0.9 1"/>
    </body>
  </worldbody>
</mujoco>
