<!--
  KUKA LBR iiwa 14 R820 with a Schunk WSG 50-like parallel-jaw gripper and a wrist RGB-D camera.
  Loaded by both MuJoCo and placo (pinocchio's MJCF parser): keep it free of <keyframe>.

  Kinematics, joint limits and link inertias follow Drake's
  manipulation/models/iiwa_description/urdf/iiwa14_no_collision.urdf (link offsets 0.1575, 0.2025,
  0.2045, 0.2155, 0.1845, 0.2155, 0.081, flange 0.045). Joint orientations are the URDF rpy values
  converted to quaternions (w x y z).

  Collision filtering: robot geoms have contype=2, conaffinity=1, objects/fixtures the MuJoCo default
  contype=conaffinity=1. Robot-robot pairs therefore never collide (self-collision is a planning
  concern), while robot-object pairs do.
-->
<mujoco model="iiwa14_wsg50">
  <compiler angle="radian" autolimits="true"/>
  <!-- noslip: MuJoCo's soft friction lets a held object creep in the pads under a steady load (a lying mug held
       by its rim turned 7-22 degrees over a carry on val); the noslip pass enforces the friction cone (<= 2 degrees),
       and the object still slips where its load leaves the cone. -->
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10" noslip_iterations="10"/>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>

  <default>
    <default class="robot">
      <geom contype="2" conaffinity="1" group="1" rgba="0.9 0.5 0.1 1"/>
      <default class="iiwa">
        <joint damping="0.5" armature="0.1"/>
      </default>
      <default class="wsg">
        <geom rgba="0.25 0.25 0.27 1"/>
      </default>
      <default class="pad">
        <geom type="box" size="0.011 0.003 0.016" friction="1.0 0.005 0.0001" condim="4"
              solref="0.01 1" rgba="0.1 0.1 0.1 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="iiwa_link_0" childclass="robot">
      <inertial pos="-0.1 0 0.07" mass="5" diaginertia="0.05 0.06 0.03"/>
      <geom name="iiwa_link_0_col" type="cylinder" size="0.1 0.075" pos="0 0 0.075" rgba="0.3 0.3 0.3 1"/>
      <body name="iiwa_link_1" pos="0 0 0.1575" childclass="iiwa">
        <inertial pos="0 -0.03 0.12" mass="5.76" diaginertia="0.033 0.0333 0.0123"/>
        <joint name="iiwa_joint_1" axis="0 0 1" range="-2.96705972839036 2.96705972839036"/>
        <geom name="iiwa_link_1_col" type="capsule" size="0.07" fromto="0 0 0.04 0 0 0.2025"/>
        <body name="iiwa_link_2" pos="0 0 0.2025" quat="0 0 0.707106781187 0.707106781187">
          <inertial pos="0.0003 0.059 0.042" mass="6.35" diaginertia="0.0305 0.0304 0.011"/>
          <joint name="iiwa_joint_2" axis="0 0 1" range="-2.0943951023932 2.0943951023932"/>
          <geom name="iiwa_link_2_col" type="capsule" size="0.07" fromto="0 0 0 0 0.2045 0"/>
          <body name="iiwa_link_3" pos="0 0.2045 0" quat="0 0 0.707106781187 0.707106781187">
            <inertial pos="0 0.03 0.13" mass="3.5" diaginertia="0.025 0.0238 0.0076"/>
            <joint name="iiwa_joint_3" axis="0 0 1" range="-2.96705972839036 2.96705972839036"/>
            <geom name="iiwa_link_3_col" type="capsule" size="0.065" fromto="0 0 0.04 0 0 0.2155"/>
            <body name="iiwa_link_4" pos="0 0 0.2155" quat="0.707106781187 0.707106781187 0 0">
              <inertial pos="0 0.067 0.034" mass="3.5" diaginertia="0.017 0.0164 0.006"/>
              <joint name="iiwa_joint_4" axis="0 0 1" range="-2.0943951023932 2.0943951023932"/>
              <geom name="iiwa_link_4_col" type="capsule" size="0.065" fromto="0 0 0 0 0.1845 0"/>
              <body name="iiwa_link_5" pos="0 0.1845 0" quat="0 0 0.707106781187 0.707106781187">
                <inertial pos="0.0001 0.021 0.076" mass="3.5" diaginertia="0.01 0.0087 0.00449"/>
                <joint name="iiwa_joint_5" axis="0 0 1" range="-2.96705972839036 2.96705972839036"/>
                <geom name="iiwa_link_5_col" type="capsule" size="0.06" fromto="0 0 0.04 0 0 0.2155"/>
                <body name="iiwa_link_6" pos="0 0 0.2155" quat="0.707106781187 0.707106781187 0 0">
                  <inertial pos="0 0.0006 0.0004" mass="1.8" diaginertia="0.0049 0.0047 0.0036"/>
                  <joint name="iiwa_joint_6" axis="0 0 1" range="-2.0943951023932 2.0943951023932"/>
                  <geom name="iiwa_link_6_col" type="capsule" size="0.055" fromto="0 0 0 0 0.081 0"/>
                  <body name="iiwa_link_7" pos="0 0.081 0" quat="0 0 0.707106781187 0.707106781187">
                    <inertial pos="0 0 0.02" mass="1.2" diaginertia="0.001 0.001 0.001"/>
                    <joint name="iiwa_joint_7" axis="0 0 1" range="-3.05432619099008 3.05432619099008"/>
                    <geom name="iiwa_link_7_col" type="cylinder" size="0.045 0.0225" pos="0 0 0.0225"
                          rgba="0.3 0.3 0.3 1"/>
                    <!-- Schunk WSG 50: flange 0.045 m after the joint-7 frame (Drake's iiwa_link_ee). -->
                    <body name="wsg_base" pos="0 0 0.045" childclass="wsg">
                      <inertial pos="0 0 0.036" mass="1.0" diaginertia="0.0022 0.0006 0.0022"/>
                      <site name="wrist_ft" size="0.01" rgba="1 0 0 0.5" group="5"/>
                      <geom name="wsg_base_col" type="box" size="0.025 0.073 0.036" pos="0 0 0.036"/>
                      <geom name="camera_bracket_col" type="box" size="0.02 0.04 0.015" pos="-0.06 0 0.03"/>
                      <!-- Primesense Carmine-like: fovy 49.134 deg gives fy = 525 px at 640x480;
                           on a bracket 6 cm off the gripper axis, tilted 0.15 rad towards it. -->
                      <camera name="wrist_camera" pos="-0.06 0 0.047" quat="0 0.997189 0 -0.074930"
                              fovy="49.134343" resolution="640 480"/>
                      <!-- Gripper frame G: centred between the pads, +z approach, +y opening axis. -->
                      <site name="tcp" pos="0 0 0.122" size="0.005" rgba="0 1 0 0.5" group="5"/>
                      <body name="wsg_finger_left" pos="0 0 0.072">
                        <inertial pos="0 0.01 0.034" mass="0.05" diaginertia="2e-5 2e-5 5e-6"/>
                        <joint name="wsg_left" type="slide" axis="0 1 0" range="0 0.055" damping="2"
                               armature="0.01"/>
                        <geom name="wsg_finger_left_col" type="box" size="0.011 0.005 0.034" pos="0 0.011 0.034"/>
                        <geom name="wsg_pad_left" class="pad" pos="0 0.003 0.05"/>
                      </body>
                      <body name="wsg_finger_right" pos="0 0 0.072">
                        <inertial pos="0 -0.01 0.034" mass="0.05" diaginertia="2e-5 2e-5 5e-6"/>
                        <joint name="wsg_right" type="slide" axis="0 -1 0" range="0 0.055" damping="2"
                               armature="0.01"/>
                        <geom name="wsg_finger_right_col" type="box" size="0.011 0.005 0.034" pos="0 -0.011 0.034"/>
                        <geom name="wsg_pad_right" class="pad" pos="0 -0.003 0.05"/>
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
  </worldbody>

  <actuator>
    <!-- Torque limits [N m]: KUKA LBR iiwa 14 R820 data sheet (320, 320, 176, 176, 110, 40, 40). -->
    <motor name="iiwa_joint_1" joint="iiwa_joint_1" ctrlrange="-320 320"/>
    <motor name="iiwa_joint_2" joint="iiwa_joint_2" ctrlrange="-320 320"/>
    <motor name="iiwa_joint_3" joint="iiwa_joint_3" ctrlrange="-176 176"/>
    <motor name="iiwa_joint_4" joint="iiwa_joint_4" ctrlrange="-176 176"/>
    <motor name="iiwa_joint_5" joint="iiwa_joint_5" ctrlrange="-110 110"/>
    <motor name="iiwa_joint_6" joint="iiwa_joint_6" ctrlrange="-40 40"/>
    <motor name="iiwa_joint_7" joint="iiwa_joint_7" ctrlrange="-40 40"/>
    <!-- Finger position servos; the simulator ramps ctrl, rewrites actuator_forcerange and, for a finger
         blocked while closing, commands it forcerange / kp further in (ctrl down to -60 / 3000 m). -->
    <general name="wsg_left" joint="wsg_left" ctrlrange="-0.02 0.055" forcerange="-60 60"
             gainprm="3000" biastype="affine" biasprm="0 -3000 -40"/>
    <general name="wsg_right" joint="wsg_right" ctrlrange="-0.02 0.055" forcerange="-60 60"
             gainprm="3000" biastype="affine" biasprm="0 -3000 -40"/>
  </actuator>

  <!-- The WSG 50's fingers are belt-coupled: they stay symmetric about the tcp, so two fingers pressing
       at their force limits still centre what they hold. -->
  <equality>
    <joint joint1="wsg_left" joint2="wsg_right" polycoef="0 1 0 0 0"/>
  </equality>

  <sensor>
    <force name="wrist_force" site="wrist_ft"/>
    <torque name="wrist_torque" site="wrist_ft"/>
  </sensor>
</mujoco>
