"""The MuJoCo puck that the collect and render tests drive: a red box on two slide joints over a floor."""

from __future__ import annotations


def puck_xml(*, damping: float, gear: float, offscreen: tuple[int, int] | None = None) -> str:
    """MJCF text of a 1 kg box (half size 0.15, centre 0.15 up) sliding along x and y, one motor per joint.

    ``damping`` is the joints' viscous damping and ``gear`` the motor force per unit of control
    (controls limited to [-1, 1]). The box has no contacts, so mass, damping and gear alone set how
    it moves. ``offscreen`` = (width, height) sizes the offscreen buffer, for tests that render.
    """
    visual = ""
    if offscreen is not None:
        width, height = offscreen
        visual = f'<visual><global offwidth="{width}" offheight="{height}"/></visual>'
    motor = f'gear="{gear:g}" ctrlrange="-1 1" ctrllimited="true"'
    return f"""
<mujoco>
  <option timestep="0.01"/>
  {visual}
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="20 20 0.1" rgba="0.2 0.2 0.2 1"/>
    <body name="trunk" pos="0 0 0.15">
      <joint name="x" type="slide" axis="1 0 0" damping="{damping:g}"/>
      <joint name="y" type="slide" axis="0 1 0" damping="{damping:g}"/>
      <geom type="box" size="0.15 0.15 0.15" mass="1" rgba="1 0 0 1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator><motor joint="x" {motor}/><motor joint="y" {motor}/></actuator>
</mujoco>
"""
