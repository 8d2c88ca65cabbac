<mujoco model="jaco_shelf">
  <!-- pathmod built-in scene: dm_control's Kinova Jaco arm (dm_control/third_party/kinova/
       jaco_arm.xml, attached as jaco/ by pathmod.scenes.robots) reaching into a shelf: boards at
       z 0.15, 0.45, 0.75 m, side walls and a back. The arm's meshes collide as MuJoCo collides
       them (convex hulls), so the scene names the MuJoCo checker. Units: metres and radians. -->
  <compiler angle="radian"/>
  <option gravity="0 0 0"/>
  <custom>
    <text name="pathmod_agent" data="jaco/b_1"/>
    <text name="pathmod_checker" data="mujoco"/>
    <numeric name="pathmod_start" data="1.47 3.67 2.96 0 0 0"/>
    <numeric name="pathmod_goal" data="0.12 2.52 4.1 0 0 0"/>
  </custom>
  <worldbody>
    <light pos="0.5 0 3" dir="0 0 -1"/>
    <geom name="floor_plate" type="box" pos="0 0 -0.02" size="1 1 0.02" rgba="0.6 0.6 0.6 1"/>
    <geom name="board_low" type="box" pos="0.6 0 0.15" size="0.15 0.3 0.015" rgba="0.7 0.6 0.5 1"/>
    <geom name="board_mid" type="box" pos="0.6 0 0.45" size="0.15 0.3 0.015" rgba="0.7 0.6 0.5 1"/>
    <geom name="board_top" type="box" pos="0.6 0 0.75" size="0.15 0.3 0.015" rgba="0.7 0.6 0.5 1"/>
    <geom name="side_left" type="box" pos="0.6 -0.315 0.38" size="0.15 0.015 0.38" rgba="0.7 0.6 0.5 1"/>
    <geom name="side_right" type="box" pos="0.6 0.315 0.38" size="0.15 0.015 0.38" rgba="0.7 0.6 0.5 1"/>
    <geom name="back" type="box" pos="0.765 0 0.38" size="0.015 0.33 0.38" rgba="0.7 0.6 0.5 1"/>
  </worldbody>
</mujoco>
