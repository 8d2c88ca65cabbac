<mujoco model="arm_shelf">
  <!-- pathmod built-in scene: a four-joint arm (hinges) reaching from above a shelf into its
       middle compartment; the operator's joint motion sweeps the forearm through the top board.
       Units: metres and radians. -->
  <compiler angle="radian"/>
  <option gravity="0 0 0"/>
  <custom>
    <text name="pathmod_agent" data="arm"/>
    <numeric name="pathmod_start" data="0.9 -1.1 0.9 0.6"/>
    <numeric name="pathmod_goal" data="0 0 0 0"/>
  </custom>
  <worldbody>
    <light pos="0.5 0 3" dir="0 0 -1"/>
    <geom name="floor_plate" type="box" pos="0.75 0 -0.02" size="0.35 0.4 0.02" rgba="0.6 0.6 0.6 1"/>
    <geom name="board_low" type="box" pos="0.75 0 0.1" size="0.2 0.3 0.02" rgba="0.7 0.6 0.5 1"/>
    <geom name="board_mid" type="box" pos="0.75 0 0.3" size="0.2 0.3 0.02" rgba="0.7 0.6 0.5 1"/>
    <geom name="board_top" type="box" pos="0.75 0 0.72" size="0.2 0.3 0.02" rgba="0.7 0.6 0.5 1"/>
    <geom name="side_left" type="box" pos="0.75 -0.32 0.37" size="0.2 0.02 0.37" rgba="0.7 0.6 0.5 1"/>
    <geom name="side_right" type="box" pos="0.75 0.32 0.37" size="0.2 0.02 0.37" rgba="0.7 0.6 0.5 1"/>
    <geom name="back" type="box" pos="0.97 0 0.37" size="0.02 0.34 0.37" rgba="0.7 0.6 0.5 1"/>
    <body name="arm" pos="0 0 0">
      <joint name="yaw" type="hinge" axis="0 0 1" range="-1.6 1.6"/>
      <geom name="base" type="capsule" fromto="0 0 0 0 0 0.5" size="0.05" rgba="0.2 0.4 0.9 1"/>
      <body name="upper" pos="0 0 0.5">
        <joint name="shoulder" type="hinge" axis="0 1 0" range="-1.6 1.6"/>
        <geom name="upper_link" type="capsule" fromto="0 0 0 0.4 0 0" size="0.035" rgba="0.2 0.4 0.9 1"/>
        <body name="fore" pos="0.4 0 0">
          <joint name="elbow" type="hinge" axis="0 1 0" range="-2.2 2.2"/>
          <geom name="fore_link" type="capsule" fromto="0 0 0 0.35 0 0" size="0.03" rgba="0.2 0.4 0.9 1"/>
          <body name="hand" pos="0.35 0 0">
            <joint name="wrist" type="hinge" axis="0 1 0" range="-2 2"/>
            <geom name="hand_link" type="capsule" fromto="0 0 0 0.12 0 0" size="0.025" rgba="0.2 0.4 0.9 1"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
