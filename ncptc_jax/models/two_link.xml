<mujoco model="two_link">
  <option gravity="0 -9.81 0" timestep="0.001" integrator="RK4">
    <flag contact="disable" constraint="disable"/>
  </option>
  <worldbody>
    <body name="link1" pos="0 0 0">
      <joint name="q1" type="hinge" axis="0 0 1" damping="0.2"/>
      <inertial pos="0.25 0 0" mass="1.0" diaginertia="0.0208333 0.0208333 0.0208333"/>
      <body name="link2" pos="0.5 0 0">
        <joint name="q2" type="hinge" axis="0 0 1" damping="0.1"/>
        <inertial pos="0.25 0 0" mass="0.5" diaginertia="0.0104167 0.0104167 0.0104167"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="q1" gear="1"/>
    <motor joint="q2" gear="1"/>
  </actuator>
</mujoco>
