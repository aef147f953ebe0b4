<!-- A two-link arm in the vertical x-z plane: hinge joints about y, torque motors, no contacts. -->
<mujoco model="two_link_arm">
  <option timestep="0.002" gravity="0 0 -9.81"/>
  <default>
    <geom contype="0" conaffinity="0"/>
    <joint type="hinge" axis="0 -1 0" damping="0.05"/>
  </default>
  <worldbody>
    <body name="upper_arm" pos="0 0 0">
      <joint name="shoulder"/>
      <geom name="upper_arm" type="capsule" fromto="0 0 0 0.5 0 0" size="0.04" mass="1.2"/>
      <body name="forearm" pos="0.5 0 0">
        <joint name="elbow"/>
        <geom name="forearm" type="capsule" fromto="0 0 0 0.4 0 0" size="0.03" mass="0.8"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder_motor" joint="shoulder" gear="1"/>
    <motor name="elbow_motor" joint="elbow" gear="1"/>
  </actuator>
</mujoco>
