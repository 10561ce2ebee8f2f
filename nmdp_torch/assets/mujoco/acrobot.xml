<!--
  Acrobot swing-up (nmdp_torch, problem=acrobot): two links (1 kg, length 1, uniform rods) in
  the x-z plane, hinges about y; a torque motor at the elbow only (under-actuated: m = 1, nv = 2).
  shoulder = elbow = 0 hangs straight down; shoulder = π, elbow = 0 is upright.
  The ctrlrange bounds the command; the actuator noise on top is never clipped (nmdp_torch
  disables MuJoCo's ctrl clamping). Euler integrator, no contacts; small joint damping.
-->
<mujoco model="acrobot">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.02" integrator="Euler" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>
  <worldbody>
    <light pos="0 -4 3" dir="0 1 -0.7" diffuse="1 1 1"/>
    <body name="upper" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.05"/>
      <inertial pos="0 0 -0.5" mass="1" diaginertia="0.0833333333 0.0833333333 1e-6"/>
      <geom name="upper" type="capsule" fromto="0 0 0 0 0 -1" size="0.04" mass="0" rgba=".2 .4 .8 1" contype="0" conaffinity="0"/>
      <body name="lower" pos="0 0 -1">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.05"/>
        <inertial pos="0 0 -0.5" mass="1" diaginertia="0.0833333333 0.0833333333 1e-6"/>
        <geom name="lower" type="capsule" fromto="0 0 0 0 0 -1" size="0.04" mass="0" rgba=".9 .3 .2 1" contype="0" conaffinity="0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="elbow" joint="elbow" gear="1" ctrllimited="true" ctrlrange="-8 8"/>
  </actuator>
</mujoco>
