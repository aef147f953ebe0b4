<!-- A user's arm, not one of the packaged models: the actuators are listed in another order than
     the joints, the shoulder motor has gear 2, and MuJoCo integrates with RK4 at 5 ms. -->
<mujoco model="user_arm">
  <option timestep="0.005" integrator="RK4" gravity="0 0 -9.81"/>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="link1" pos="0 0 0.2">
      <joint name="hip" type="hinge" axis="0 1 0" damping="0.1" armature="0.01"/>
      <geom type="capsule" fromto="0 0 0 0.35 0 0.1" size="0.035" density="1500"/>
      <body name="link2" pos="0.35 0 0.1">
        <joint name="knee" type="hinge" axis="0 1 0" damping="0.1" armature="0.005"/>
        <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.025" density="1500"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="knee_motor" joint="knee" gear="1"/>
    <motor name="hip_motor" joint="hip" gear="2"/>
  </actuator>
</mujoco>
