<!--
  pytest-pbs default scene: "put the red cube in the bowl".
  Units: metres, kilograms, seconds, radians. World frame: z up, table top at z = 0,
  +x points from the robot base towards the front camera, +y to the robot's left.
  See scenes/README.md for the layout, the action and the cameras.
-->
<mujoco model="pbs_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="pyramidal" gravity="0 0 -9.81">
    <flag warmstart="enable"/>
  </option>

  <visual>
    <global offwidth="1024" offheight="1024"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
    <map znear="0.01" zfar="8"/>
  </visual>

  <default>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001" friction="1 0.005 0.0001"/>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1"/>
    </default>
  </default>

  <asset>
    <material name="table" rgba="0.55 0.45 0.35 1" specular="0" shininess="0" reflectance="0"/>
    <material name="metal" rgba="0.35 0.35 0.38 1" specular="0" shininess="0" reflectance="0"/>
    <material name="finger" rgba="0.15 0.15 0.15 1" specular="0" shininess="0" reflectance="0"/>
    <material name="red" rgba="0.85 0.1 0.1 1" specular="0" shininess="0" reflectance="0"/>
    <material name="orange" rgba="0.85 0.25 0.1 1" specular="0" shininess="0" reflectance="0"/>
    <material name="bowl" rgba="0.2 0.35 0.8 1" specular="0" shininess="0" reflectance="0"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0.2 0 1.5" dir="-0.1 0 -1" directional="true" castshadow="false"
           diffuse="0.5 0.5 0.5" specular="0 0 0"/>

    <!-- Table: top surface at z = 0, 0.9 m x 0.9 m, centred on the world origin. -->
    <geom name="table" type="box" pos="0 0 -0.02" size="0.45 0.45 0.02" material="table"/>

    <!-- Robot base (the column the gantry hangs from), centred at (-0.36, 0). -->
    <geom name="robot_base" type="cylinder" pos="-0.36 0 0.15" size="0.06 0.15" material="metal"/>

    <!-- Parking plate for the distractor when a rollout removes it (behind the front camera). -->
    <geom name="parking" type="box" pos="2.0 0 -0.01" size="0.05 0.05 0.01" material="metal"/>

    <!-- Cameras. "front" looks at the table from the front, slightly to the side and above, so
         that the target and the distractor can overlap in view. "top" is orthographic, looks
         straight down (image right = +x, image up = +y) and covers 0.9 m x 0.9 m. -->
    <camera name="front" pos="0.52 0 0.50" xyaxes="0 1 0 -0.666 0 0.7459" fovy="52"/>
    <camera name="top" pos="0 0 1.2" xyaxes="1 0 0 0 1 0" orthographic="true" fovy="0.9"/>

    <!-- The gripper: a Cartesian gantry (three slide joints, world-aligned) carrying a two-finger
         hand. The hand frame origin is the grasp point between the fingertips, so the gantry
         joint values are the grasp point's world position. -->
    <body name="hand" pos="0 0 0" gravcomp="1">
      <joint name="hand_x" type="slide" axis="1 0 0" range="-0.35 0.35" damping="5"/>
      <joint name="hand_y" type="slide" axis="0 1 0" range="-0.35 0.35" damping="5"/>
      <joint name="hand_z" type="slide" axis="0 0 1" range="0.0 0.40" damping="5"/>
      <inertial pos="0 0 0.06" mass="0.8" diaginertia="0.002 0.002 0.002"/>
      <geom name="palm" type="box" pos="0 0 0.075" size="0.02 0.065 0.012" material="metal"/>
      <geom name="wrist" type="cylinder" pos="0 0 0.12" size="0.015 0.035" material="metal"
            class="visual"/>
      <camera name="wrist" pos="0.10 0 0.17" xyaxes="0 1 0 -0.8396 0 0.5433" fovy="70"/>
      <body name="finger_left" pos="0 0 0" gravcomp="1">
        <joint name="finger_left" type="slide" axis="0 1 0" range="0 0.045" damping="2"/>
        <inertial pos="0 0.008 0.03" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
        <geom name="finger_left" type="box" pos="0 0.007 0.03" size="0.012 0.007 0.035"
              material="finger" friction="1.5 0.01 0.0002" condim="4"/>
      </body>
      <body name="finger_right" pos="0 0 0" gravcomp="1">
        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 0.045" damping="2"/>
        <inertial pos="0 -0.008 0.03" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
        <geom name="finger_right" type="box" pos="0 -0.007 0.03" size="0.012 0.007 0.035"
              material="finger" friction="1.5 0.01 0.0002" condim="4"/>
      </body>
    </body>

    <!-- Target: a red 4 cm cube. -->
    <body name="target" pos="0 -0.12 0.02">
      <freejoint name="target"/>
      <geom name="target" type="box" size="0.02 0.02 0.02" mass="0.05" material="red"
            friction="1.5 0.01 0.0002" condim="4"/>
    </body>

    <!-- Distractor: an orange cube of the same shape and size as the target (a look-alike). -->
    <body name="distractor" pos="0.15 0.0 0.02">
      <freejoint name="distractor"/>
      <geom name="distractor" type="box" size="0.02 0.02 0.02" mass="0.05" material="orange"
            friction="1.5 0.01 0.0002" condim="4"/>
    </body>

    <!-- Goal: a square bowl (tray), inner 11 cm x 11 cm, rim 3.5 cm high. A mocap body, so a
         reset can jitter its position without touching the model. -->
    <body name="bowl" mocap="true" pos="0 0.14 0">
      <geom name="bowl_floor" type="box" pos="0 0 0.004" size="0.063 0.063 0.004" material="bowl"/>
      <geom name="bowl_wall_px" type="box" pos="0.059 0 0.0215" size="0.004 0.063 0.0135"
            material="bowl"/>
      <geom name="bowl_wall_nx" type="box" pos="-0.059 0 0.0215" size="0.004 0.063 0.0135"
            material="bowl"/>
      <geom name="bowl_wall_py" type="box" pos="0 0.059 0.0215" size="0.055 0.004 0.0135"
            material="bowl"/>
      <geom name="bowl_wall_ny" type="box" pos="0 -0.059 0.0215" size="0.055 0.004 0.0135"
            material="bowl"/>
    </body>
  </worldbody>

  <contact>
    <exclude body1="hand" body2="finger_left"/>
    <exclude body1="hand" body2="finger_right"/>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>

  <actuator>
    <position name="hand_x" joint="hand_x" kp="1500" kv="70" ctrlrange="-0.35 0.35"
              forcerange="-60 60"/>
    <position name="hand_y" joint="hand_y" kp="1500" kv="70" ctrlrange="-0.35 0.35"
              forcerange="-60 60"/>
    <position name="hand_z" joint="hand_z" kp="1500" kv="70" ctrlrange="0.0 0.40"
              forcerange="-60 60"/>
    <position name="finger_left" joint="finger_left" kp="300" kv="5" ctrlrange="0 0.045"
              forcerange="-8 8"/>
    <position name="finger_right" joint="finger_right" kp="300" kv="5" ctrlrange="0 0.045"
              forcerange="-8 8"/>
  </actuator>
</mujoco>
