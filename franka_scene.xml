<!--
  Stacking world of "Achieving Goals using Reward Shaping and Curriculum Learning" (Anca et al.):
  a Franka Panda on a stand, a table, three free 6 cm cubes, goal markers and two cameras.

  The Panda is written for this project from the robot's published kinematics (Franka's modified DH
  parameters, expressed as the body offsets/rotations of its URDF), joint limits from the datasheet,
  finger travel 0 to 0.04 m per finger. Collision geometry is primitives (capsules and boxes) on every
  link that can reach the table or an object; the robot does not collide with itself (the release ran
  without self-collision too), so contacts stay cheap.

  Sizes and positions: docs/reference.md "Scene" (table 0.88 x 1.0 x 0.15 m centred at
  (0.55, 0, 0.075), robot base at (0, 0, 0.15), 6 cm cubes).

  Variants (1 to 6 objects, tetrominoes) are built from this file at load time with mujoco.MjSpec in
  stack_env.build_model(); this file is the 3-cube default and loads on its own in `python -m mujoco.viewer`.

  Physics choices (checked by tests/test_scene.py and `python stack_env.py demo`):
  - timestep 1/240 s, 4 substeps per 1/60 s control step. One physics step costs the same whatever
    the timestep (54-76 us single-threaded in stacker episodes, docs/physics.md), so the step count
    sets the price; at 1/120 s the grasp pads chatter and a lifted cube slides, at 1/240 s a grasped
    cube holds and a 3-cube tower stands still for 10 s.
  - implicitfast integrator: the position actuators' damping (kv) is integrated implicitly, so the
    release's drive gains (stiffness 400, damping 80) are stable at this timestep.
  - pyramidal friction cones (MuJoCo's default): with elliptic cones and impratio 10 a pinched cube
    was squeezed out of the grip the moment the hand started to lift (measured: 0 of 16 lifts held,
    16 of 16 with pyramidal cones).
  - finger pads: contact stiffness set directly (solref="-50000 -300": N/m and N s/m), not as a time
    constant: MuJoCo's mass-scaled default let a 30 N pinch push the pads 7 mm into a 0.2 kg cube and
    shoot it out; with this stiffness a pinched cube is penetrated by 0.3 mm.
  - finger pads: condim 4 (torsional friction) so a cube held off-centre does not spin in the grip;
    friction 1.5 on the pads, 1.0 on cubes and table. The pads have priority 1: a contact with a pad takes
    the pad's stiffness, friction and condim (MuJoCo >= 4.1 has no solmix to weigh the pair's parameters).
  - the robot links carry gravcomp="1": the release disabled gravity on the Franka, which is what a
    real Panda's controller does too, so the position drives only track targets.
  - sleep enabled (MuJoCo's default tolerance, 1 mm/s): a cube at rest costs nothing until the hand or
    another object touches it; MuJoCo wakes it then. Under the scripted stacker's contacts the physics runs
    1.9x faster with every guard unchanged (tools/physics_study.py). The robot never sleeps (it is actuated).
  - fingers: position actuators with kp 1000 (the release's 1e6 would need a far smaller timestep)
    and force limit 30 N, enough to pinch a 0.22 kg cube with margin (50 N squeezed cubes out).
-->
<mujoco model="franka_stack">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.0041666667" integrator="implicitfast" cone="pyramidal" impratio="1"
          iterations="30" ls_iterations="10">
    <!-- No silent MuJoCo auto-reset: a diverged env keeps its NaN, stack_env detects and resets it.
         sleep: an object at rest (below 1 mm/s for 10 steps) is not simulated until something touches it. -->
    <flag warmstart="enable" autoreset="disable" sleep="enable"/>
  </option>

  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.26 0.28" rgb2="0.3 0.31 0.33" width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="6 6"/>
    <material name="table" rgba="0.62 0.48 0.34 1"/>
    <material name="panda_white" rgba="0.95 0.95 0.95 1"/>
    <material name="panda_dark" rgba="0.2 0.2 0.22 1"/>
    <material name="pad" rgba="0.1 0.1 0.1 1"/>
  </asset>

  <default>
    <default class="panda">
      <joint armature="0.1" damping="1"/>
      <geom type="capsule" material="panda_white" contype="2" conaffinity="1" condim="3" friction="1 0.005 0.0001"/>
      <position kp="400" kv="80" forcerange="-87 87"/>
      <default class="panda_wrist">
        <position forcerange="-12 12"/>
      </default>
      <default class="finger">
        <joint type="slide" axis="0 1 0" range="0 0.04" armature="0.05" damping="2"/>
        <geom type="box" material="panda_dark"/>
        <position kp="1000" kv="20" forcerange="-30 30" ctrlrange="0 0.04"/>
        <default class="pad">
          <geom material="pad" condim="4" friction="1.5 0.02 0.0001" solref="-50000 -300" priority="1"/>
        </default>
      </default>
    </default>
    <default class="object">
      <geom type="box" contype="1" conaffinity="3" condim="4" friction="1 0.005 0.0001" density="1000"/>
    </default>
    <default class="static">
      <geom contype="1" conaffinity="2" condim="3" friction="1 0.005 0.0001"/>
    </default>
  </default>

  <worldbody>
    <light name="key" pos="0.6 -0.6 1.6" dir="-0.1 0.4 -1" directional="true" diffuse="0.6 0.6 0.6"/>
    <geom name="floor" class="static" type="plane" size="2 2 0.05" material="floor"/>
    <geom name="stand" class="static" type="box" size="0.1 0.1 0.075" pos="0 0 0.075" material="panda_dark"/>
    <geom name="table" class="static" type="box" size="0.44 0.5 0.075" pos="0.55 0 0.075" material="table"/>

    <camera name="front" pos="1.7 0 0.95" xyaxes="0 1 0 -0.461 0 0.887" fovy="45"/>
    <camera name="side" pos="0.55 -1.5 0.85" xyaxes="0.998 0.067 0 -0.025 0.370 0.928" fovy="50"/>

    <!-- Goal marker (no collision): a sphere of 3 cm radius at the goal, as in the release, plus the
         outline of each tower slot. Moved to an environment's goal when rendering. -->
    <body name="goal" mocap="true" pos="0.55 0 0.18">
      <geom name="goal_marker" type="sphere" size="0.012" rgba="0.1 0.3 0.9 0.9" contype="0" conaffinity="0" group="2"/>
      <geom name="slot0" type="box" size="0.03 0.03 0.03" rgba="0.1 0.3 0.9 0.15" contype="0" conaffinity="0" group="2"/>
      <geom name="slot1" type="box" size="0.03 0.03 0.03" pos="0 0 0.06" rgba="0.1 0.3 0.9 0.1" contype="0" conaffinity="0" group="2"/>
      <geom name="slot2" type="box" size="0.03 0.03 0.03" pos="0 0 0.12" rgba="0.1 0.3 0.9 0.07" contype="0" conaffinity="0" group="2"/>
    </body>

    <!-- Franka Panda. Body frames follow the URDF (which encodes the modified DH parameters:
         d1 = 0.333, d3 = 0.316, a3 = 0.0825, a4 = -0.0825, d5 = 0.384, a6 = 0.088, flange 0.107). -->
    <body name="link0" childclass="panda" pos="0 0 0.15">
      <geom name="link0_c" type="cylinder" size="0.075 0.07" pos="0 0 0.07" material="panda_white"/>
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <inertial mass="4.97" pos="0 -0.04 -0.05" diaginertia="0.7 0.7 0.01"/>
        <joint name="joint1" axis="0 0 1" range="-2.8973 2.8973"/>
        <geom name="link1_c" fromto="0 0 -0.19 0 0 -0.06" size="0.065"/>
        <geom name="link1_s" fromto="0 -0.065 0 0 0.065 0" size="0.065"/>
        <body name="link2" quat="0.70710678 -0.70710678 0 0" gravcomp="1">
          <inertial mass="0.646" pos="0 -0.07 0.03" diaginertia="0.008 0.03 0.03"/>
          <joint name="joint2" axis="0 0 1" range="-1.7628 1.7628"/>
          <geom name="link2_c" fromto="0 -0.03 0 0 -0.2 0" size="0.06"/>
          <body name="link3" pos="0 -0.316 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
            <inertial mass="3.23" pos="0.04 0.02 -0.03" diaginertia="0.04 0.03 0.01"/>
            <joint name="joint3" axis="0 0 1" range="-2.8973 2.8973"/>
            <geom name="link3_c" fromto="0 0 -0.12 0 0 -0.03" size="0.06"/>
            <geom name="link3_e" fromto="0.0825 0 0.02 0.0825 0 -0.07" size="0.055" material="panda_dark"/>
            <body name="link4" pos="0.0825 0 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
              <inertial mass="3.59" pos="-0.05 0.1 0.03" diaginertia="0.03 0.01 0.03"/>
              <joint name="joint4" axis="0 0 1" range="-3.0718 -0.0698"/>
              <geom name="link4_c" fromto="0 0 0 -0.0825 0.1 0" size="0.055"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="0.70710678 -0.70710678 0 0" gravcomp="1">
                <inertial mass="1.23" pos="0 0.04 -0.11" diaginertia="0.04 0.03 0.01"/>
                <joint name="joint5" axis="0 0 1" range="-2.8973 2.8973"/>
                <geom name="link5_c" fromto="0 0.02 -0.28 0 0 -0.04" size="0.055"/>
                <geom name="link5_w" fromto="0 0.08 -0.24 0 0.08 -0.12" size="0.03"/>
                <body name="link6" quat="0.70710678 0.70710678 0 0" gravcomp="1">
                  <inertial mass="1.67" pos="0.06 -0.01 0.01" diaginertia="0.002 0.004 0.005"/>
                  <joint name="joint6" axis="0 0 1" range="-0.0175 3.7525"/>
                  <geom name="link6_c" fromto="0 0 -0.03 0 0 0.02" size="0.05" material="panda_dark"/>
                  <geom name="link6_a" fromto="0.01 0 0 0.088 0 0" size="0.045"/>
                  <body name="link7" pos="0.088 0 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
                    <inertial mass="0.735" pos="0 0 0.08" diaginertia="0.01 0.01 0.01"/>
                    <joint name="joint7" axis="0 0 1" range="-2.8973 2.8973"/>
                    <site name="hand" size="0.01" rgba="1 0 0 0" group="3"/>
                    <geom name="link7_c" fromto="0 0 -0.01 0 0 0.09" size="0.045" material="panda_dark"/>
                    <body name="hand" pos="0 0 0.107" quat="0.92387953 0 0 -0.38268343" gravcomp="1">
                      <inertial mass="0.73" pos="0 0 0.03" diaginertia="0.001 0.0025 0.0017"/>
                      <geom name="hand_c" type="box" size="0.025 0.1 0.028" pos="0 0 0.03"/>
                      <geom name="hand_cam" type="box" size="0.02 0.04 0.02" pos="0.04 0 0.015" material="panda_dark"/>
                      <body name="left_finger" pos="0 0 0.0584" gravcomp="1">
                        <inertial mass="0.015" pos="0 0.01 0.03" diaginertia="2e-5 2e-5 5e-6"/>
                        <joint name="finger_joint1" class="finger"/>
                        <site name="left_finger" size="0.004" rgba="0 1 0 0" group="3"/>
                        <geom name="left_finger_c" class="finger" size="0.0105 0.009 0.016" pos="0 0.018 0.016"/>
                        <geom name="left_pad" class="pad" type="box" size="0.0095 0.008 0.0125" pos="0 0.008 0.0415"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1" gravcomp="1">
                        <inertial mass="0.015" pos="0 0.01 0.03" diaginertia="2e-5 2e-5 5e-6"/>
                        <joint name="finger_joint2" class="finger"/>
                        <site name="right_finger" size="0.004" rgba="0 1 0 0" group="3"/>
                        <geom name="right_finger_c" class="finger" size="0.0105 0.009 0.016" pos="0 0.018 0.016"/>
                        <geom name="right_pad" class="pad" type="box" size="0.0095 0.008 0.0125" pos="0 0.008 0.0415"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- Objects: 6 cm cubes of density 1000 (0.216 kg), resting on the table. Order in the file is
         the fixed object order; stack_env permutes the order per episode for curriculum 1c. -->
    <body name="object0" pos="0.45 -0.15 0.18">
      <freejoint name="object0"/>
      <geom name="object0" class="object" size="0.03 0.03 0.03" rgba="0.85 0.15 0.15 1"/>
    </body>
    <body name="object1" pos="0.55 0 0.18">
      <freejoint name="object1"/>
      <geom name="object1" class="object" size="0.03 0.03 0.03" rgba="0.15 0.7 0.2 1"/>
    </body>
    <body name="object2" pos="0.65 0.15 0.18">
      <freejoint name="object2"/>
      <geom name="object2" class="object" size="0.03 0.03 0.03" rgba="0.2 0.35 0.9 1"/>
    </body>
  </worldbody>

  <actuator>
    <position name="joint1" class="panda" joint="joint1" ctrlrange="-2.8973 2.8973"/>
    <position name="joint2" class="panda" joint="joint2" ctrlrange="-1.7628 1.7628"/>
    <position name="joint3" class="panda" joint="joint3" ctrlrange="-2.8973 2.8973"/>
    <position name="joint4" class="panda" joint="joint4" ctrlrange="-3.0718 -0.0698"/>
    <position name="joint5" class="panda_wrist" joint="joint5" ctrlrange="-2.8973 2.8973"/>
    <position name="joint6" class="panda_wrist" joint="joint6" ctrlrange="-0.0175 3.7525"/>
    <position name="joint7" class="panda_wrist" joint="joint7" ctrlrange="-2.8973 2.8973"/>
    <position name="finger_joint1" class="finger" joint="finger_joint1"/>
    <position name="finger_joint2" class="finger" joint="finger_joint2"/>
  </actuator>

  <keyframe>
    <!-- The release's home pose q_home (docs/reference.md "Robot start and action"). -->
    <key name="home" qpos="0.1 0.348 -0.103 -1.95 0 2.26 0.785398 0.024 0.024
                           0.45 -0.15 0.18 1 0 0 0  0.55 0 0.18 1 0 0 0  0.65 0.15 0.18 1 0 0 0"
         ctrl="0.1 0.348 -0.103 -1.95 0 2.26 0.785398 0.024 0.024" mpos="0.55 0 0.18" mquat="1 0 0 0"/>
  </keyframe>
</mujoco>
