<!-- 7-joint arm modelled on the Franka Emika Panda.
     Kinematics: the Panda's published joint frames (as in MuJoCo Menagerie's panda.xml).
     Inertial parameters: the identified values published by Gaz et al., "Dynamic
     identification of the Franka Emika Panda robot with retrieval of feasible parameters
     using penalty-based optimization", IEEE RA-L 2019 (masses and centres of mass as
     published; inertia tensors reduced to their diagonals). Joint damping and rotor
     armature: representative values. Written by hand for ncptc-jax; no download. -->
<mujoco model="panda">
  <option gravity="0 0 -9.81" timestep="0.001" integrator="RK4">
    <flag contact="disable" constraint="disable"/>
  </option>
  <default>
    <joint type="hinge" axis="0 0 1" damping="0.5" armature="0.1"/>
  </default>
  <worldbody>
    <body name="link1" pos="0 0 0.333">
      <joint name="joint1"/>
      <inertial pos="0.003875 0.002081 -0.04762" mass="4.970684" diaginertia="0.70337 0.70661 0.0091170"/>
      <body name="link2" quat="0.7071068 -0.7071068 0 0">
        <joint name="joint2"/>
        <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926" diaginertia="0.0079620 0.028110 0.025995"/>
        <body name="link3" pos="0 -0.316 0" quat="0.7071068 0.7071068 0 0">
          <joint name="joint3"/>
          <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604" diaginertia="0.037242 0.036155 0.010830"/>
          <body name="link4" pos="0.0825 0 0" quat="0.7071068 0.7071068 0 0">
            <joint name="joint4" damping="0.4" armature="0.08"/>
            <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895" diaginertia="0.025853 0.019552 0.028323"/>
            <body name="link5" pos="-0.0825 0.384 0" quat="0.7071068 -0.7071068 0 0">
              <joint name="joint5" damping="0.2" armature="0.04"/>
              <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946" diaginertia="0.035549 0.029474 0.008627"/>
              <body name="link6" quat="0.7071068 0.7071068 0 0">
                <joint name="joint6" damping="0.2" armature="0.04"/>
                <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555" diaginertia="0.001964 0.004354 0.005433"/>
                <body name="link7" pos="0.088 0 0" quat="0.7071068 0.7071068 0 0">
                  <joint name="joint7" damping="0.1" armature="0.02"/>
                  <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522" diaginertia="0.012516 0.010027 0.004815"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
