<!--
  Allegro Hand v3/v4 (right hand), collision primitives only, for jaxgws.hands.

  Kinematic data (link offsets, joint frames, joint axes and ranges) are those published by
  Wonik Robotics / SimLab in the Allegro Hand URDF description
  (github.com/simlabrobotics/allegro_hand_ros, allegro_hand_description_right.urdf, BSD licence),
  as also carried by the MuJoCo Menagerie "wonik_allegro" model (BSD-2-Clause). The geometry below
  (boxes, capsules and fingertip spheres sized to the real links) was written for this project.

  Frame: the palm frame of the URDF; fingers extend along +z, flex about +y and so close towards +x
  (the palm faces +x). The root body has no joint: the wrist pose is applied outside this file.
  Contact geoms: ff_tip, mf_tip, rf_tip, th_tip (spheres on the fingertip pads).
  Position actuators: kp 20 N m/rad, at most 5 N m, stronger than the real motors (about 0.7 N m)
  so that a squeeze of a tenth of a joint range presses a 0.6 kg object firmly.
-->
<mujoco model="allegro_right">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" cone="elliptic" impratio="10"/>

  <default>
    <default class="allegro">
      <joint axis="0 1 0" damping="0.1" armature="0.001"/>
      <position kp="20" forcerange="-5 5"/>
      <geom density="800" friction="1 0.01 0.0001" condim="4" rgba="0.25 0.25 0.25 1"/>
      <default class="tip">
        <geom type="sphere" size="0.012" rgba="0.9 0.9 0.9 1"/>
      </default>
      <default class="base">
        <joint axis="0 0 1" range="-0.47 0.47"/>
      </default>
      <default class="proximal">
        <joint range="-0.196 1.61"/>
      </default>
      <default class="medial">
        <joint range="-0.174 1.709"/>
      </default>
      <default class="distal">
        <joint range="-0.227 1.618"/>
      </default>
      <default class="thumb_base">
        <joint axis="-1 0 0" range="0.263 1.396"/>
      </default>
      <default class="thumb_proximal">
        <joint axis="0 0 1" range="-0.105 1.163"/>
      </default>
      <default class="thumb_medial">
        <joint range="-0.189 1.644"/>
      </default>
      <default class="thumb_distal">
        <joint range="-0.162 1.719"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="palm" childclass="allegro">
      <geom name="palm" type="box" size="0.0204 0.0565 0.0475" pos="-0.0093 0 -0.0475"/>

      <body name="ff_base" pos="0 0.0435 -0.001542" quat="0.999048 -0.0436194 0 0">
        <joint name="ffj0" class="base"/>
        <geom name="ff_base" type="box" size="0.0098 0.0137 0.0082" pos="0 0 0.0082"/>
        <body name="ff_proximal" pos="0 0 0.0164">
          <joint name="ffj1" class="proximal"/>
          <geom name="ff_proximal" type="capsule" size="0.0095" fromto="0 0 0.008 0 0 0.046"/>
          <body name="ff_medial" pos="0 0 0.054">
            <joint name="ffj2" class="medial"/>
            <geom name="ff_medial" type="capsule" size="0.0095" fromto="0 0 0.007 0 0 0.031"/>
            <body name="ff_distal" pos="0 0 0.0384">
              <joint name="ffj3" class="distal"/>
              <geom name="ff_distal" type="capsule" size="0.0095" fromto="0 0 0.006 0 0 0.018"/>
              <geom name="ff_tip" class="tip" pos="0 0 0.029"/>
            </body>
          </body>
        </body>
      </body>

      <body name="mf_base" pos="0 0 0.0007">
        <joint name="mfj0" class="base"/>
        <geom name="mf_base" type="box" size="0.0098 0.0137 0.0082" pos="0 0 0.0082"/>
        <body name="mf_proximal" pos="0 0 0.0164">
          <joint name="mfj1" class="proximal"/>
          <geom name="mf_proximal" type="capsule" size="0.0095" fromto="0 0 0.008 0 0 0.046"/>
          <body name="mf_medial" pos="0 0 0.054">
            <joint name="mfj2" class="medial"/>
            <geom name="mf_medial" type="capsule" size="0.0095" fromto="0 0 0.007 0 0 0.031"/>
            <body name="mf_distal" pos="0 0 0.0384">
              <joint name="mfj3" class="distal"/>
              <geom name="mf_distal" type="capsule" size="0.0095" fromto="0 0 0.006 0 0 0.018"/>
              <geom name="mf_tip" class="tip" pos="0 0 0.029"/>
            </body>
          </body>
        </body>
      </body>

      <body name="rf_base" pos="0 -0.0435 -0.001542" quat="0.999048 0.0436194 0 0">
        <joint name="rfj0" class="base"/>
        <geom name="rf_base" type="box" size="0.0098 0.0137 0.0082" pos="0 0 0.0082"/>
        <body name="rf_proximal" pos="0 0 0.0164">
          <joint name="rfj1" class="proximal"/>
          <geom name="rf_proximal" type="capsule" size="0.0095" fromto="0 0 0.008 0 0 0.046"/>
          <body name="rf_medial" pos="0 0 0.054">
            <joint name="rfj2" class="medial"/>
            <geom name="rf_medial" type="capsule" size="0.0095" fromto="0 0 0.007 0 0 0.031"/>
            <body name="rf_distal" pos="0 0 0.0384">
              <joint name="rfj3" class="distal"/>
              <geom name="rf_distal" type="capsule" size="0.0095" fromto="0 0 0.006 0 0 0.018"/>
              <geom name="rf_tip" class="tip" pos="0 0 0.029"/>
            </body>
          </body>
        </body>
      </body>

      <body name="th_base" pos="-0.0182 0.019333 -0.045987" quat="0.477714 -0.521334 -0.521334 -0.477714">
        <joint name="thj0" class="thumb_base"/>
        <geom name="th_base" type="box" size="0.0179 0.017 0.0227" pos="-0.0179 0.009 0.0145"/>
        <body name="th_proximal" pos="-0.027 0.005 0.0399">
          <joint name="thj1" class="thumb_proximal"/>
          <geom name="th_proximal" type="capsule" size="0.0095" fromto="0 0 0.004 0 0 0.014"/>
          <body name="th_medial" pos="0 0 0.0177">
            <joint name="thj2" class="thumb_medial"/>
            <geom name="th_medial" type="capsule" size="0.0095" fromto="0 0 0.007 0 0 0.045"/>
            <body name="th_distal" pos="0 0 0.0514">
              <joint name="thj3" class="thumb_distal"/>
              <geom name="th_distal" type="capsule" size="0.0095" fromto="0 0 0.006 0 0 0.030"/>
              <geom name="th_tip" class="tip" pos="0 0 0.043"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="palm" body2="ff_base"/>
    <exclude body1="palm" body2="mf_base"/>
    <exclude body1="palm" body2="rf_base"/>
    <exclude body1="palm" body2="th_base"/>
    <exclude body1="palm" body2="th_proximal"/>
  </contact>

  <actuator>
    <position name="ffa0" joint="ffj0" class="allegro" ctrlrange="-0.47 0.47"/>
    <position name="ffa1" joint="ffj1" class="allegro" ctrlrange="-0.196 1.61"/>
    <position name="ffa2" joint="ffj2" class="allegro" ctrlrange="-0.174 1.709"/>
    <position name="ffa3" joint="ffj3" class="allegro" ctrlrange="-0.227 1.618"/>
    <position name="mfa0" joint="mfj0" class="allegro" ctrlrange="-0.47 0.47"/>
    <position name="mfa1" joint="mfj1" class="allegro" ctrlrange="-0.196 1.61"/>
    <position name="mfa2" joint="mfj2" class="allegro" ctrlrange="-0.174 1.709"/>
    <position name="mfa3" joint="mfj3" class="allegro" ctrlrange="-0.227 1.618"/>
    <position name="rfa0" joint="rfj0" class="allegro" ctrlrange="-0.47 0.47"/>
    <position name="rfa1" joint="rfj1" class="allegro" ctrlrange="-0.196 1.61"/>
    <position name="rfa2" joint="rfj2" class="allegro" ctrlrange="-0.174 1.709"/>
    <position name="rfa3" joint="rfj3" class="allegro" ctrlrange="-0.227 1.618"/>
    <position name="tha0" joint="thj0" class="allegro" ctrlrange="0.263 1.396"/>
    <position name="tha1" joint="thj1" class="allegro" ctrlrange="-0.105 1.163"/>
    <position name="tha2" joint="thj2" class="allegro" ctrlrange="-0.189 1.644"/>
    <position name="tha3" joint="thj3" class="allegro" ctrlrange="-0.162 1.719"/>
  </actuator>
</mujoco>
