<!-- A quadrotor: one free body (the paper's mass and inertia) and four rotors, each a thrust
     along the body z axis at the end of an arm, with the rotor's reaction torque about z. -->
<mujoco model="quadrotor">
  <option timestep="0.0025" gravity="0 0 -9.81"/>
  <default>
    <geom contype="0" conaffinity="0"/>
    <general ctrllimited="true" ctrlrange="0 40"/>
  </default>
  <worldbody>
    <body name="quadrotor" pos="0 0 0">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="4.34" diaginertia="0.0820 0.0845 0.1377"/>
      <geom name="frame" type="box" size="0.315 0.02 0.01"/>
      <geom name="frame_cross" type="box" size="0.02 0.315 0.01"/>
      <site name="rotor_front" pos="0.315 0 0"/>
      <site name="rotor_left" pos="0 0.315 0"/>
      <site name="rotor_back" pos="-0.315 0 0"/>
      <site name="rotor_right" pos="0 -0.315 0"/>
    </body>
  </worldbody>
  <actuator>
    <!-- gear: force (0 0 1) along the site's z, reaction torque 0.0135 N m per N about z -->
    <general name="thrust_front" site="rotor_front" gear="0 0 1 0 0 -0.0135"/>
    <general name="thrust_left" site="rotor_left" gear="0 0 1 0 0 0.0135"/>
    <general name="thrust_back" site="rotor_back" gear="0 0 1 0 0 -0.0135"/>
    <general name="thrust_right" site="rotor_right" gear="0 0 1 0 0 0.0135"/>
  </actuator>
</mujoco>
