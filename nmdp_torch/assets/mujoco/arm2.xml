<!--
  Two-joint planar arm reaching a target (nmdp_torch, problem=arm2): m = 2 actuators.
  Two links (1 kg, length 0.5, uniform rods) in the horizontal x-y plane (hinges about z, so
  gravity does no work); a torque motor at each joint. qpos = 0: the arm stretched along x.
  The ctrlranges bound the commands; the noise on top is never clipped. Euler, no contacts,
  small joint damping.
-->
<mujoco model="arm2">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.02" integrator="Euler" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" diffuse="1 1 1"/>
    <geom name="target" type="sphere" pos="0.3 0.6 0" size="0.03" rgba="0 .8 0 .6" contype="0" conaffinity="0"/>
    <body name="upper" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 0 1" damping="0.1"/>
      <inertial pos="0.25 0 0" mass="1" diaginertia="1e-6 0.0208333333 0.0208333333"/>
      <geom name="upper" type="capsule" fromto="0 0 0 0.5 0 0" size="0.03" mass="0" rgba=".2 .4 .8 1" contype="0" conaffinity="0"/>
      <body name="lower" pos="0.5 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" damping="0.1"/>
        <inertial pos="0.25 0 0" mass="1" diaginertia="1e-6 0.0208333333 0.0208333333"/>
        <geom name="lower" type="capsule" fromto="0 0 0 0.5 0 0" size="0.03" mass="0" rgba=".9 .3 .2 1" contype="0" conaffinity="0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder" joint="shoulder" gear="1" ctrllimited="true" ctrlrange="-5 5"/>
    <motor name="elbow" joint="elbow" gear="1" ctrllimited="true" ctrlrange="-5 5"/>
  </actuator>
</mujoco>
