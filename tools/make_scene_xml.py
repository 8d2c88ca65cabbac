"""Regenerate the paper scenes' MJCF files (pathmod/scenes/data/{narrow,walls,hook_rigid}.xml).

maze.xml and arm_shelf.xml are written by hand (docs/scenes.md and docs/strategies.md describe
them).

The XML files are the source of truth that ships; this script documents how they were made.
Run: python tools/make_scene_xml.py
"""

import os

HERE = os.path.join(os.path.dirname(__file__), "..", "pathmod", "scenes", "data")


def custom(agent, bounds, start, goal):
    f = lambda v: " ".join(f"{x:g}" for x in v)
    return f"""  <custom>
    <text name="pathmod_agent" data="{agent}"/>
    <numeric name="pathmod_bounds" data="{f(bounds)}"/>
    <numeric name="pathmod_start" data="{f(start)}"/>
    <numeric name="pathmod_goal" data="{f(goal)}"/>
  </custom>
"""


def wall_with_window(name, x, thick, half_extent, wy, wz, wh, rgba):
    """Four boxes around a rectangular window centred at (wy, wz), half sizes wh=(hy, hz)."""
    E, (hy, hz) = half_extent, wh
    t = thick / 2
    parts = [  # (name, center y, center z, half y, half z)
        ("top", 0.0, (wz + hz + E) / 2, E, (E - (wz + hz)) / 2),
        ("bottom", 0.0, (wz - hz - E) / 2, E, (E + (wz - hz)) / 2),
        ("left", (wy - hy - E) / 2, wz, (E + (wy - hy)) / 2, hz),
        ("right", (wy + hy + E) / 2, wz, (E - (wy + hy)) / 2, hz),
    ]
    return "".join(
        f'    <geom name="{name}_{p}" type="box" pos="{x:g} {cy:g} {cz:g}" size="{t:g} {sy:g} {sz:g}" rgba="{rgba}"/>\n'
        for p, cy, cz, sy, sz in parts)


def narrow():
    # two plates 0.2 thick with a 0.8 gap; the 0.8 x 0.6 x 0.4 box starts between them
    return f"""<mujoco model="narrow">
  <!-- pathmod built-in scene: Narrow (Consuegra et al., section 3.2). Units: metres. -->
  <option gravity="0 0 0"/>
{custom("agent", (-2, -3, -1.5, 24, 3, 2.5), (0, 0, 0, 1, 0, 0, 0), (22.5, 0, 0.95, 1, 0, 0, 0))}  <worldbody>
    <light pos="4 0 10" dir="0 0 -1"/>
    <geom name="plate_low" type="box" pos="1.9 0 -0.5" size="5.9 4 0.1" rgba="0.6 0.6 0.65 0.5"/>
    <geom name="plate_high" type="box" pos="1.9 0 0.5" size="5.9 4 0.1" rgba="0.6 0.6 0.65 0.5"/>
    <body name="agent">
      <freejoint name="agent_free"/>
      <geom name="agent_box" type="box" size="0.4 0.3 0.2" rgba="0.2 0.4 0.9 1"/>
    </body>
  </worldbody>
</mujoco>
"""


WALLS_X = (2.5, 5.5, 8.5, 11.5, 14.5)
WINDOWS = ((0.30, 0.10), (-0.20, 0.28), (0.12, -0.30), (-0.32, -0.08), (0.25, 0.22))


def walls():
    body = "".join(wall_with_window(f"wall{i}", x, 0.2, 1.2, wy, wz, (0.21, 0.21), "0.7 0.6 0.5 0.6")
                   for i, (x, (wy, wz)) in enumerate(zip(WALLS_X, WINDOWS)))
    return f"""<mujoco model="walls">
  <!-- pathmod built-in scene: Walls (section 3.3): five walls, one 0.42 m window each, 0.3 m cube. -->
  <option gravity="0 0 0"/>
{custom("agent", (-0.5, -1, -1, 16.5, 1, 1), (0, 0, 0, 1, 0, 0, 0), (16, 0, 0, 1, 0, 0, 0))}  <worldbody>
    <light pos="8 0 10" dir="0 0 -1"/>
{body}    <body name="agent">
      <freejoint name="agent_free"/>
      <geom name="agent_cube" type="box" size="0.15 0.15 0.15" rgba="0.2 0.4 0.9 1"/>
    </body>
  </worldbody>
</mujoco>
"""


def hook_rigid():
    # walls 4 thick at x=100 (horizontal slot 40 x 4) and x=200 (vertical slot 4 x 40)
    w1 = wall_with_window("wall1", 100, 4, 62, 0, 0, (20, 2), "0.7 0.6 0.5 0.6")
    w2 = wall_with_window("wall2", 200, 4, 62, 0, 0, (2, 20), "0.7 0.6 0.5 0.6")
    c45 = 0.7071067811865476
    return f"""<mujoco model="hook_rigid">
  <!-- pathmod built-in scene: Hook-Rigid (section 3.4). A flat J-shaped hook, 2 thick, must pass a
       horizontal slot, roll 90 degrees, then pass a vertical slot. Units: centimetres. -->
  <option gravity="0 0 0"/>
{custom("agent", (0, -60, -60, 300, 60, 60), (40, 0, 0, 1, 0, 0, 0), (260, 0, 0, c45, c45, 0, 0))}  <worldbody>
    <light pos="150 0 200" dir="0 0 -1"/>
{w1}{w2}    <body name="agent">
      <freejoint name="agent_free"/>
      <geom name="hook_shaft" type="box" pos="0 -3 0" size="15 1 1" rgba="0.2 0.4 0.9 1"/>
      <geom name="hook_bend" type="box" pos="14 2 0" size="1 6 1" rgba="0.2 0.4 0.9 1"/>
      <geom name="hook_tip" type="box" pos="9 7 0" size="4 1 1" rgba="0.2 0.4 0.9 1"/>
    </body>
  </worldbody>
</mujoco>
"""


if __name__ == "__main__":
    for name, fn in (("narrow", narrow), ("walls", walls), ("hook_rigid", hook_rigid)):
        with open(os.path.join(HERE, f"{name}.xml"), "w") as f:
            f.write(fn())
        print("wrote", name)
