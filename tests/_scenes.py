"""Tiny MuJoCo scenes for strategy tests: a cube, one wall with (or without) a gap, one low box."""

from __future__ import annotations

import numpy as np

from pathmod.scene import Scene


def _scene(name: str, geoms: str) -> Scene:
    xml = f"""<mujoco model="{name}">
  <option gravity="0 0 0"/>
  <custom>
    <text name="pathmod_agent" data="agent"/>
    <numeric name="pathmod_bounds" data="-1 -1 -0.2 3 1 0.2"/>
    <numeric name="pathmod_start" data="0 0 0 1 0 0 0"/>
    <numeric name="pathmod_goal" data="2 0 0 1 0 0 0"/>
  </custom>
  <worldbody>
{geoms}
    <body name="agent">
      <freejoint/>
      <geom name="cube" type="box" size="0.1 0.1 0.1"/>
    </body>
  </worldbody>
</mujoco>"""
    return Scene.from_xml(xml, name=name)


def gap_wall() -> Scene:
    """A wall at x=1 with a 0.4 wide gap at y in [0.6, 1]: the straight line hits the wall."""
    return _scene("gap_wall", '    <geom type="box" pos="1 -0.3 0" size="0.05 0.9 0.5"/>')


def closed_wall() -> Scene:
    """A wall across the whole space: no path exists."""
    return _scene("closed_wall", '    <geom type="box" pos="1 0 0" size="0.05 2 1"/>')


def side_wall() -> Scene:
    """A wall beside the line (y <= -0.15) along its whole length: see ``dip``."""
    return _scene("side_wall", '    <geom type="box" pos="1 -0.35 0" size="2.5 0.2 0.5"/>')


def dip(scene: Scene, n: int = 101, depth: float = 0.05) -> np.ndarray:
    """The line, swerving toward the side wall in the middle: penetrates it by ``depth`` at most
    (retraction's case: shallow, sideways)."""
    q = line(scene, n)
    t = np.linspace(0, 1, n)
    q[:, 1] -= (0.05 + depth) * np.sin(np.pi * t) ** 2
    return q


def line(scene: Scene, n: int = 101) -> np.ndarray:
    return scene.space.interpolate(scene.start, scene.goal, np.linspace(0, 1, n))


def cage() -> Scene:
    """A closed box (walls 0.1 thick, inside 0.5 x 0.5) around x = 1 on the line: a line from
    start to goal enters it through one wall and leaves through the other, so its nodes inside
    are valid but no motion leads out of the box from them."""
    walls = "\n".join(f'    <geom type="box" pos="{x} {y} 0" size="{sx} {sy} 0.5"/>' for x, y, sx, sy in
                      ((0.7, 0, 0.05, 0.35), (1.3, 0, 0.05, 0.35), (1, 0.3, 0.35, 0.05), (1, -0.3, 0.35, 0.05)))
    return _scene("cage", walls)
