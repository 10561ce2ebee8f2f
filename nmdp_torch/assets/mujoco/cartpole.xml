<!--
  Cart-pole swing-up (nmdp_torch, problem=cartpole).

  A cart (1 kg) on a frictionless rail along x (slide joint, no range limit: the cost keeps it
  near the origin) carries a pole (0.1 kg, length 1, uniform rod) on a hinge about y.
  hinge = 0 hangs down, hinge = π is upright. One force actuator on the cart, gear 1; the
  ctrlrange bounds the policy's *command*; nmdp_torch switches MuJoCo's ctrl clamping off, so
  the actuator noise on top is never clipped. Euler integrator, no contacts, no damping.
-->
<mujoco model="cartpole">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.02" integrator="Euler" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>
  <worldbody>
    <light pos="0 -4 3" dir="0 1 -0.7" diffuse="1 1 1"/>
    <geom name="rail" type="capsule" fromto="-3 0 0 3 0 0" size="0.01" rgba=".3 .3 .3 1" contype="0" conaffinity="0"/>
    <body name="cart" pos="0 0 0">
      <joint name="slider" type="slide" axis="1 0 0"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
      <geom name="cart" type="box" size="0.15 0.1 0.07" mass="0" rgba=".7 .5 .3 1" contype="0" conaffinity="0"/>
      <body name="pole" pos="0 0 0">
        <joint name="hinge" type="hinge" axis="0 1 0"/>
        <inertial pos="0 0 -0.5" mass="0.1" diaginertia="0.0083333333 0.0083333333 1e-8"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 -1" size="0.03" mass="0" rgba=".2 .4 .8 1" contype="0" conaffinity="0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="force" joint="slider" gear="1" ctrllimited="true" ctrlrange="-10 10"/>
  </actuator>
</mujoco>
