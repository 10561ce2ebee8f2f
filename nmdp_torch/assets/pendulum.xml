<!--
  The simple pendulum of the paper's section 5.1 (nmdp_torch, problem=pendulum).

  A hinge about the y axis with a point mass m = 1 at l = 1 below it: α = qpos = 0 hangs
  down, α = π is upright. Gravity 9.81, no damping, no armature, no contacts, so the
  dynamics are exactly  ω' = ω + dt (−g sin α + u),  α' = α + dt ω'  (MuJoCo's Euler
  integrator is semi-implicit: velocity first, then position with the new velocity).
  The rotational inertia about the hinge is m l² + 1e-14: MuJoCo refuses a body whose
  own inertia is zero, and 1e-14 changes one step by ~1e-15.
  The motor has gear 1 and no control limit: the policy bounds its command |u_c| ≤ 5
  and the actuator noise is added on top, so the applied torque is unbounded.
  The timestep below is the default; nmdp_torch.problems.pendulum.load_model(dt) overrides it.
-->
<mujoco model="pendulum">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.05" integrator="Euler" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".9 .9 .9" rgb2=".8 .8 .8" width="64" height="64"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0 -3 3" dir="0 1 -1" diffuse="1 1 1"/>
    <geom name="backdrop" type="plane" pos="0 0.3 0" zaxis="0 -1 0" size="2 2 0.1" material="grid"
          contype="0" conaffinity="0"/>
    <geom name="axle" type="cylinder" fromto="0 -0.1 0 0 0.1 0" size="0.04" rgba=".3 .3 .3 1"
          contype="0" conaffinity="0"/>
    <body name="pole" pos="0 0 0">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="0" armature="0" frictionloss="0"/>
      <inertial pos="0 0 -1" mass="1" diaginertia="1e-14 1e-14 1e-14"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0 0 -1" size="0.02" mass="0" rgba=".2 .4 .8 1"
            contype="0" conaffinity="0"/>
      <geom name="bob" type="sphere" pos="0 0 -1" size="0.08" mass="0" rgba=".9 .3 .2 1"
            contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="torque" joint="hinge" gear="1" ctrllimited="false"/>
  </actuator>
</mujoco>
