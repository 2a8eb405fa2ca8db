<!--
  Unitree Go2-class quadruped for dmpc, written by hand from published figures (no meshes, no downloads).

  Sources of the numbers:
    * Unitree's public URDF, unitreerobotics/unitree_ros, robots/go2_description/urdf/go2_description.urdf:
      link masses (base 6.921 kg, hip 0.678, thigh 1.152, calf 0.154, foot 0.04), centres of mass, diagonal
      inertias (the small off-diagonal products are dropped), joint origins (hip +-0.1934 x / +-0.0465 y,
      thigh +-0.0955 y, calf and foot -0.213 z), joint ranges and the collision primitives (trunk box
      0.3762 x 0.0935 x 0.114, hip cylinder r 0.046, thigh box 0.213 x 0.0245 x 0.034, calf cylinder
      r 0.012-0.013, foot sphere r 0.022).
    * Unitree Go2 product specification: peak joint torque 23.7 N m (hip, thigh) and 45.43 N m (calf, the
      knee figure of the spec sheet; the URDF's <limit effort> says 35.55). Torque limits are applied in
      Python (dmpc/robots/go2/constants.py), not here, because the PD law runs in Python.
    * Standing pose and PD gains as in legged_gym / unitree_rl_gym's Go2 config (Kp 40, Kd 1 in the paper).
    * Joint armature (reflected rotor inertia) and damping of the order used by MuJoCo Menagerie's
      unitree_go2 model (armature 0.01 kg m^2, small viscous damping).
  Total mass: 6.921 + 4 * (0.678 + 1.152 + 0.154 + 0.04) = 15.017 kg.

  Joint order (qpos[7:], qvel[6:], ctrl): FR, FL, RR, RL x hip, thigh, calf.
  Actuators are plain torque motors (gear 1, ctrl = joint torque in N m); ctrlrange is left unlimited on
  purpose: the env clips to the torque limits itself, so the applied torque is exactly the one it reports.
  Collision filtering: robot geoms have contype 1 / conaffinity 0 and the ground has contype 0 /
  conaffinity 1, so the robot collides with the ground (and terrain) but never with itself.
  Geom groups: ground and terrain are group 0, every robot geom group 1 (the env's height ray only
  sees group 0). Every robot geom has priority 1 and the ground 0, so a robot-ground contact uses the
  robot geom's friction, solref and solimp as they are (no mixing): the env writes the episode's
  contact friction into the robot geoms (dmpc/robots/go2/randomization.py). Terrain (slope, rough hfield) is added in code by dmpc.robots.go2.env.build_model.
-->
<mujoco model="go2">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" cone="pyramidal"/>

  <visual>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1"/>
  </visual>

  <asset>
    <texture name="skybox" type="skybox" builtin="gradient" rgb1="0.5 0.7 0.9" rgb2="0.1 0.15 0.25" width="512"
             height="512"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.3 0.35" rgb2="0.35 0.4 0.45" width="512"
             height="512" mark="edge" markrgb="0.6 0.6 0.6"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true" reflectance="0.1"/>
    <material name="terrain" rgba="0.45 0.4 0.33 1"/>
    <material name="body" rgba="0.85 0.85 0.88 1"/>
    <material name="dark" rgba="0.15 0.15 0.17 1"/>
    <material name="foot" rgba="0.1 0.1 0.1 1"/>
  </asset>

  <default>
    <default class="go2">
      <joint type="hinge" armature="0.01" damping="0.1"/>
      <motor gear="1"/>
      <geom contype="1" conaffinity="0" condim="3" group="1" priority="1" friction="1 0.005 0.0001" material="body"/>
      <default class="hip">
        <joint axis="1 0 0" range="-1.0472 1.0472"/>
      </default>
      <default class="front_thigh">
        <joint axis="0 1 0" range="-1.5708 3.4907"/>
      </default>
      <default class="rear_thigh">
        <joint axis="0 1 0" range="-0.5236 4.5379"/>
      </default>
      <default class="calf">
        <joint axis="0 1 0" range="-2.7227 -0.83776"/>
      </default>
      <default class="foot">
        <geom type="sphere" size="0.022" pos="-0.002 0 0" condim="3" priority="1" friction="1 0.005 0.0001"
              solref="0.005 1" material="foot"/>
      </default>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0 0 4" dir="0 0 -1" directional="true" diffuse="0.6 0.6 0.6" castshadow="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" contype="0" conaffinity="1" condim="3"
          friction="1 0.005 0.0001"/>

    <body name="trunk" pos="0 0 0.33" childclass="go2">
      <freejoint name="root"/>
      <inertial pos="0.021112 0 -0.005366" mass="6.921" diaginertia="0.02448 0.098077 0.107"/>
      <geom name="trunk" type="box" size="0.1881 0.04675 0.057"/>
      <geom name="head" type="cylinder" size="0.05 0.045" pos="0.285 0 0.01" zaxis="0 1 0" material="dark"/>
      <site name="imu" pos="0 0 0" size="0.01"/>
      <camera name="track" mode="trackcom" pos="0 -1.6 0.5" xyaxes="1 0 0 0 0.3 1"/>
      <camera name="side" mode="track" pos="0 -1.2 0.1" xyaxes="1 0 0 0 0 1"/>

      <!-- front right -->
      <body name="FR_hip" pos="0.1934 -0.0465 0">
        <inertial pos="-0.0054 -0.00194 -0.000105" mass="0.678" diaginertia="0.00048 0.000884 0.000596"/>
        <joint name="FR_hip" class="hip"/>
        <geom name="FR_hip" type="cylinder" size="0.046 0.02" pos="0 -0.08 0" zaxis="0 1 0" material="dark"/>
        <body name="FR_thigh" pos="0 -0.0955 0">
          <inertial pos="-0.00374 0.0223 -0.0327" mass="1.152" diaginertia="0.00584 0.0058 0.00103"/>
          <joint name="FR_thigh" class="front_thigh"/>
          <geom name="FR_thigh" type="box" size="0.017 0.01225 0.1065" pos="0 0 -0.1065"/>
          <body name="FR_calf" pos="0 0 -0.213">
            <inertial pos="0.00548 0.000975 -0.115" mass="0.154" diaginertia="0.00108 0.0011 3.29e-05"/>
            <joint name="FR_calf" class="calf"/>
            <geom name="FR_calf" type="capsule" size="0.013" fromto="0.02 0 -0.005 0.0 0 -0.185" material="dark"/>
            <body name="FR_foot" pos="0 0 -0.213">
              <inertial pos="0 0 0" mass="0.04" diaginertia="9.6e-06 9.6e-06 9.6e-06"/>
              <geom name="FR_foot" class="foot"/>
              <site name="FR_foot" pos="0 0 0" size="0.01"/>
            </body>
          </body>
        </body>
      </body>

      <!-- front left -->
      <body name="FL_hip" pos="0.1934 0.0465 0">
        <inertial pos="-0.0054 0.00194 -0.000105" mass="0.678" diaginertia="0.00048 0.000884 0.000596"/>
        <joint name="FL_hip" class="hip"/>
        <geom name="FL_hip" type="cylinder" size="0.046 0.02" pos="0 0.08 0" zaxis="0 1 0" material="dark"/>
        <body name="FL_thigh" pos="0 0.0955 0">
          <inertial pos="-0.00374 -0.0223 -0.0327" mass="1.152" diaginertia="0.00584 0.0058 0.00103"/>
          <joint name="FL_thigh" class="front_thigh"/>
          <geom name="FL_thigh" type="box" size="0.017 0.01225 0.1065" pos="0 0 -0.1065"/>
          <body name="FL_calf" pos="0 0 -0.213">
            <inertial pos="0.00548 -0.000975 -0.115" mass="0.154" diaginertia="0.00108 0.0011 3.29e-05"/>
            <joint name="FL_calf" class="calf"/>
            <geom name="FL_calf" type="capsule" size="0.013" fromto="0.02 0 -0.005 0.0 0 -0.185" material="dark"/>
            <body name="FL_foot" pos="0 0 -0.213">
              <inertial pos="0 0 0" mass="0.04" diaginertia="9.6e-06 9.6e-06 9.6e-06"/>
              <geom name="FL_foot" class="foot"/>
              <site name="FL_foot" pos="0 0 0" size="0.01"/>
            </body>
          </body>
        </body>
      </body>

      <!-- rear right -->
      <body name="RR_hip" pos="-0.1934 -0.0465 0">
        <inertial pos="0.0054 -0.00194 -0.000105" mass="0.678" diaginertia="0.00048 0.000884 0.000596"/>
        <joint name="RR_hip" class="hip"/>
        <geom name="RR_hip" type="cylinder" size="0.046 0.02" pos="0 -0.08 0" zaxis="0 1 0" material="dark"/>
        <body name="RR_thigh" pos="0 -0.0955 0">
          <inertial pos="-0.00374 0.0223 -0.0327" mass="1.152" diaginertia="0.00584 0.0058 0.00103"/>
          <joint name="RR_thigh" class="rear_thigh"/>
          <geom name="RR_thigh" type="box" size="0.017 0.01225 0.1065" pos="0 0 -0.1065"/>
          <body name="RR_calf" pos="0 0 -0.213">
            <inertial pos="0.00548 0.000975 -0.115" mass="0.154" diaginertia="0.00108 0.0011 3.29e-05"/>
            <joint name="RR_calf" class="calf"/>
            <geom name="RR_calf" type="capsule" size="0.013" fromto="0.02 0 -0.005 0.0 0 -0.185" material="dark"/>
            <body name="RR_foot" pos="0 0 -0.213">
              <inertial pos="0 0 0" mass="0.04" diaginertia="9.6e-06 9.6e-06 9.6e-06"/>
              <geom name="RR_foot" class="foot"/>
              <site name="RR_foot" pos="0 0 0" size="0.01"/>
            </body>
          </body>
        </body>
      </body>

      <!-- rear left -->
      <body name="RL_hip" pos="-0.1934 0.0465 0">
        <inertial pos="0.0054 0.00194 -0.000105" mass="0.678" diaginertia="0.00048 0.000884 0.000596"/>
        <joint name="RL_hip" class="hip"/>
        <geom name="RL_hip" type="cylinder" size="0.046 0.02" pos="0 0.08 0" zaxis="0 1 0" material="dark"/>
        <body name="RL_thigh" pos="0 0.0955 0">
          <inertial pos="-0.00374 -0.0223 -0.0327" mass="1.152" diaginertia="0.00584 0.0058 0.00103"/>
          <joint name="RL_thigh" class="rear_thigh"/>
          <geom name="RL_thigh" type="box" size="0.017 0.01225 0.1065" pos="0 0 -0.1065"/>
          <body name="RL_calf" pos="0 0 -0.213">
            <inertial pos="0.00548 -0.000975 -0.115" mass="0.154" diaginertia="0.00108 0.0011 3.29e-05"/>
            <joint name="RL_calf" class="calf"/>
            <geom name="RL_calf" type="capsule" size="0.013" fromto="0.02 0 -0.005 0.0 0 -0.185" material="dark"/>
            <body name="RL_foot" pos="0 0 -0.213">
              <inertial pos="0 0 0" mass="0.04" diaginertia="9.6e-06 9.6e-06 9.6e-06"/>
              <geom name="RL_foot" class="foot"/>
              <site name="RL_foot" pos="0 0 0" size="0.01"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="FR_hip" joint="FR_hip" class="go2"/>
    <motor name="FR_thigh" joint="FR_thigh" class="go2"/>
    <motor name="FR_calf" joint="FR_calf" class="go2"/>
    <motor name="FL_hip" joint="FL_hip" class="go2"/>
    <motor name="FL_thigh" joint="FL_thigh" class="go2"/>
    <motor name="FL_calf" joint="FL_calf" class="go2"/>
    <motor name="RR_hip" joint="RR_hip" class="go2"/>
    <motor name="RR_thigh" joint="RR_thigh" class="go2"/>
    <motor name="RR_calf" joint="RR_calf" class="go2"/>
    <motor name="RL_hip" joint="RL_hip" class="go2"/>
    <motor name="RL_thigh" joint="RL_thigh" class="go2"/>
    <motor name="RL_calf" joint="RL_calf" class="go2"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 0 0.33 1 0 0 0
                           -0.1 0.8 -1.5  0.1 0.8 -1.5  -0.1 1.0 -1.5  0.1 1.0 -1.5"/>
  </keyframe>
</mujoco>
