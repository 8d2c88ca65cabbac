<mujoco model="hook_rigid">
  <!-- pathmod built-in scene: Hook-Rigid (section 3.4). A flat J-shaped hook, 2 thick, must pass a
       horizontal slot, roll 90 degrees, then pass a vertical slot. Units: centimetres. -->
  <option gravity="0 0 0"/>
  <custom>
    <text name="pathmod_agent" data="agent"/>
    <numeric name="pathmod_bounds" data="0 -60 -60 300 60 60"/>
    <numeric name="pathmod_start" data="40 0 0 1 0 0 0"/>
    <numeric name="pathmod_goal" data="260 0 0 0.707107 0.707107 0 0"/>
  </custom>
  <worldbody>
    <light pos="150 0 200" dir="0 0 -1"/>
    <geom name="wall1_top" type="box" pos="100 0 32" size="2 62 30" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall1_bottom" type="box" pos="100 0 -32" size="2 62 30" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall1_left" type="box" pos="100 -41 0" size="2 21 2" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall1_right" type="box" pos="100 41 0" size="2 21 2" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall2_top" type="box" pos="200 0 41" size="2 62 21" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall2_bottom" type="box" pos="200 0 -41" size="2 62 21" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall2_left" type="box" pos="200 -32 0" size="2 30 20" rgba="0.7 0.6 0.5 0.6"/>
    <geom name="wall2_right" type="box" pos="200 32 0" size="2 30 20" rgba="0.7 0.6 0.5 0.6"/>
    <body name="agent">
      <freejoint name="agent_free"/>
      <geom name="hook_shaft" type="box" pos="0 -3 0" size="15 1 1" rgba="0.2 0.4 0.9 1"/>
      <geom name="hook_bend" type="box" pos="14 2 0" size="1 6 1" rgba="0.2 0.4 0.9 1"/>
      <geom name="hook_tip" type="box" pos="9 7 0" size="4 1 1" rgba="0.2 0.4 0.9 1"/>
    </body>
  </worldbody>
</mujoco>
