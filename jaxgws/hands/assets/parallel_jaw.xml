<!--
  Parallel-jaw gripper for jaxgws.hands (written for this project; collision primitives only).

  Hand root frame: the palm's top face is the plane z = 0, the fingers point along +z and the jaw
  closes along x. The two pads are 4 cm tall boxes whose inner faces sit at x = +left_slide and
  x = -right_slide (metres from the centre plane x = 0) and span z = 0.045 .. 0.085; the grasp
  centre of a closed jaw is (0, 0, 0.065). Each slide joint counts the opening of its finger:
  0 = pad on the centre plane, 0.055 = fully open (11 cm between the pads). Closing a finger means
  lowering its joint value; the position actuators (kp 8000 N/m, at most 60 N) follow that sign.

  The pads are soft fingers: condim 4 gives them torsional friction (friction[1], metres) besides
  the sliding friction friction[0].
-->
<mujoco model="parallel_jaw">
  <compiler angle="radian"/>

  <default>
    <default class="jaw">
      <geom type="box" rgba="0.35 0.35 0.4 1" density="1000" condim="3" friction="0.5 0.005 0.0001"/>
      <joint type="slide" range="0 0.055" limited="true" damping="40" armature="0.05"/>
      <position kp="8000" ctrlrange="0 0.055" ctrllimited="true" forcerange="-60 60"
                forcelimited="true"/>
      <default class="pad">
        <geom rgba="0.85 0.45 0.2 1" condim="4" friction="0.5 0.005 0.0001"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="palm" childclass="jaw">
      <geom name="palm" size="0.075 0.025 0.01" pos="0 0 -0.01"/>
      <body name="left_finger" pos="0 0 0">
        <joint name="left_slide" axis="1 0 0"/>
        <geom name="left_pad" class="pad" size="0.005 0.015 0.02" pos="0.005 0 0.065"/>
        <geom name="left_link" size="0.005 0.015 0.0425" pos="0.015 0 0.0425"/>
      </body>
      <body name="right_finger" pos="0 0 0">
        <joint name="right_slide" axis="-1 0 0"/>
        <geom name="right_pad" class="pad" size="0.005 0.015 0.02" pos="-0.005 0 0.065"/>
        <geom name="right_link" size="0.005 0.015 0.0425" pos="-0.015 0 0.0425"/>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="left_finger" body2="right_finger"/>
  </contact>

  <actuator>
    <position name="left_slide" joint="left_slide" class="jaw"/>
    <position name="right_slide" joint="right_slide" class="jaw"/>
  </actuator>
</mujoco>
