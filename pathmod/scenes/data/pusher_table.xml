<mujoco model="pusher_table">
  <!-- pathmod built-in scene: gymnasium's MuJoCo pusher arm (gymnasium/envs/mujoco/assets/
       pusher.xml, 7 hinges, attached as pusher/ by pathmod.scenes.robots) over a table with three
       boxes. In the model only the gripper's three capsules collide (its links have contype =
       conaffinity = 0), and the scene keeps that. The option values match the arm's file so the
       attachment raises no conflict. Units: metres and radians. -->
  <compiler angle="radian"/>
  <option gravity="0 0 0" timestep="0.01" iterations="20"/>
  <custom>
    <text name="pathmod_agent" data="pusher/r_shoulder_pan_link"/>
    <numeric name="pathmod_start" data="-0.07 1.16 -0.64 -1.67 -0.94 -0.82 1.16"/>
    <numeric name="pathmod_goal" data="1.35 0.17 1.64 -0.61 0.92 -1.08 0.58"/>
  </custom>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="table" type="box" pos="0 0.5 -0.35" size="1 1 0.025" rgba="0.8 0.8 0.8 1"/>
    <geom name="box_a" type="box" pos="0.45 -0.25 -0.25" size="0.06 0.06 0.075" rgba="0.8 0.3 0.3 1"/>
    <geom name="box_b" type="box" pos="0.55 0.05 -0.22" size="0.05 0.12 0.105" rgba="0.3 0.7 0.3 1"/>
    <geom name="box_c" type="box" pos="0.4 0.3 -0.27" size="0.08 0.05 0.055" rgba="0.3 0.3 0.8 1"/>
  </worldbody>
</mujoco>
