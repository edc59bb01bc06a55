<!-- 6-joint arm modelled on the DENSO VP-6242 of the paper's experiment.
     Kinematics from the VP-6242's public data sheet dimensions (base-to-shoulder 0.280 m,
     upper arm 0.210 m, elbow offset 0.075 m, forearm 0.210 m, flange 0.070 m), in the
     standard anthropomorphic layout. Masses and inertias: estimates consistent with the
     catalogue's 13 kg total (uniform-rod links plus motors); DENSO publishes no inertial
     parameters. Written by hand for ncptc-jax; no download. -->
<mujoco model="vp6242">
  <option gravity="0 0 -9.81" timestep="0.001" integrator="RK4">
    <flag contact="disable" constraint="disable"/>
  </option>
  <default>
    <joint type="hinge" damping="0.3" armature="0.05"/>
  </default>
  <worldbody>
    <body name="base_link" pos="0 0 0.125">
      <joint name="j1" axis="0 0 1"/>
      <inertial pos="0 0 0.08" mass="2.5" diaginertia="0.012 0.012 0.006"/>
      <body name="upper_arm" pos="0 0 0.155">
        <joint name="j2" axis="0 1 0"/>
        <inertial pos="0 0 0.105" mass="2.2" diaginertia="0.0095 0.0095 0.0020"/>
        <body name="elbow" pos="0 0 0.210">
          <joint name="j3" axis="0 1 0"/>
          <inertial pos="0.03 0 0.02" mass="1.4" diaginertia="0.0030 0.0032 0.0020"/>
          <body name="forearm" pos="-0.075 0 0.075">
            <joint name="j4" axis="0 0 1" damping="0.15" armature="0.02"/>
            <inertial pos="0 0 0.07" mass="1.1" diaginertia="0.0050 0.0050 0.0008"/>
            <body name="wrist" pos="0 0 0.135">
              <joint name="j5" axis="0 1 0" damping="0.1" armature="0.01"/>
              <inertial pos="0 0 0.02" mass="0.5" diaginertia="0.0004 0.0004 0.0003"/>
              <body name="flange" pos="0 0 0.070">
                <joint name="j6" axis="0 0 1" damping="0.05" armature="0.005"/>
                <inertial pos="0 0 0.01" mass="0.2" diaginertia="0.00008 0.00008 0.00012"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
