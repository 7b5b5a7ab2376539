<mujoco model="panda">
  <!-- Franka Emika Panda (7 joints), Craig's modified Denavit-Hartenberg frames.
       Kinematics: Franka Emika, "Robot and interface specifications", Denavit-Hartenberg parameters:
         a = (0, 0, 0, 0.0825, -0.0825, 0, 0.088) m, d = (0.333, 0, 0.316, 0, 0.384, 0, 0) m,
         alpha_{i-1} = (0, -pi/2, pi/2, pi/2, -pi/2, pi/2, pi/2); flange d = 0.107 m. Body link_i sits at
         Rx(alpha_{i-1}) Tx(a_{i-1}) Tz(d_i) in link_{i-1}, i.e. pos = (a_{i-1}, -sin(alpha_{i-1}) d_i,
         cos(alpha_{i-1}) d_i), quat = Rx(alpha_{i-1}); the site "tool" is the flange (no hand).
       Inertial parameters: C. Gaz, M. Cognetti, A. Oliva, P. Robuffo Giordano, A. De Luca, "Dynamic identification
         of the Franka Emika Panda robot with retrieval of feasible parameters using penalty-based optimization",
         IEEE RA-L 4(4), 2019, as written in MuJoCo Menagerie's franka_emika_panda/panda.xml (masses, COMs and
         inertias about the COM in the link frames).
       Armature 0.01 kg m^2 and zero damping as jaxhybrid's paper arm; no meshes (capsules for pictures).
       Rated limits: Franka Emika, "Robot and interface specifications" (limits for Panda): joint ranges
         q1, q3, q5, q7 +-2.8973, q2 +-1.7628, q4 [-3.0718, -0.0698], q6 [-0.0175, 3.7525] rad; joint speeds
         2.1750 rad/s (q1-q4) and 2.6100 rad/s (q5-q7); torques 87 N m (q1-q4) and 12 N m (q5-q7), as
         forcerange; the speeds as <numeric name="velocity_limit/JOINT"> (MJCF has no speed limit). -->
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="RK4" gravity="0 0 -9.81"/>
  <default>
    <joint type="hinge" axis="0 0 1" damping="0" armature="0.01"/>
    <geom contype="0" conaffinity="0" rgba="0.7 0.7 0.75 1"/>
    <motor ctrllimited="false" gear="1"/>
  </default>
  <custom>
    <numeric name="velocity_limit/joint1" data="2.175"/>
    <numeric name="velocity_limit/joint2" data="2.175"/>
    <numeric name="velocity_limit/joint3" data="2.175"/>
    <numeric name="velocity_limit/joint4" data="2.175"/>
    <numeric name="velocity_limit/joint5" data="2.61"/>
    <numeric name="velocity_limit/joint6" data="2.61"/>
    <numeric name="velocity_limit/joint7" data="2.61"/>
  </custom>
  <worldbody>
    <light name="light" pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="2 2 0.01" pos="0 0 0" rgba="0.85 0.85 0.85 1"/>

    <body name="link0" pos="0 0 0">
      <geom name="base_geom" type="cylinder" size="0.08 0.05" pos="0 0 0.05" rgba="0.3 0.3 0.3 1"/>
      <body name="link1" pos="0.0 0.0 0.333" quat="1 0 0 0">
        <inertial pos="0.003875 0.002081 -0.04762" mass="4.970684" fullinertia="0.70337 0.70661 0.009117 -0.000139 0.006772 0.019169"/>
        <joint name="joint1" range="-2.8973 2.8973"/>
        <geom type="cylinder" size="0.055 0.06" rgba="0.95 0.95 0.95 1"/>
        <body name="link2" pos="0.0 0.0 0.0" quat="1 -1 0 0">
          <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926" fullinertia="0.007962 0.02811 0.025995 -0.003925 0.010254 0.000704"/>
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom type="cylinder" size="0.055 0.06" rgba="0.95 0.95 0.95 1"/>
          <body name="link3" pos="0.0 -0.316 0.0" quat="1 1 0 0">
            <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604" fullinertia="0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"/>
            <joint name="joint3" range="-2.8973 2.8973"/>
            <geom type="cylinder" size="0.055 0.06" rgba="0.95 0.95 0.95 1"/>
            <body name="link4" pos="0.0825 0.0 0.0" quat="1 1 0 0">
              <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895" fullinertia="0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"/>
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom type="cylinder" size="0.055 0.06" rgba="0.95 0.95 0.95 1"/>
              <body name="link5" pos="-0.0825 0.384 0.0" quat="1 -1 0 0">
                <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946" fullinertia="0.035549 0.029474 0.008627 -0.002117 -0.004037 0.000229"/>
                <joint name="joint5" range="-2.8973 2.8973"/>
                <geom type="cylinder" size="0.055 0.06" rgba="0.95 0.95 0.95 1"/>
                <body name="link6" pos="0.0 0.0 0.0" quat="1 1 0 0">
                  <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555" fullinertia="0.001964 0.004354 0.005433 0.000109 -0.001158 0.000341"/>
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom type="cylinder" size="0.055 0.06" rgba="0.95 0.95 0.95 1"/>
                  <body name="link7" pos="0.088 0.0 0.0" quat="1 1 0 0">
                    <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522" fullinertia="0.012516 0.010027 0.004815 -0.000428 -0.001196 -0.000741"/>
                    <joint name="joint7" range="-2.8973 2.8973"/>
                    <geom type="cylinder" size="0.055 0.06" rgba="0.95 0.95 0.95 1"/>
                    <geom type="capsule" fromto="0 0 0 0 0 0.107" size="0.04"/>
                    <site name="tool" pos="0 0 0.107" size="0.005"/>
                    <geom name="tool_tip" type="sphere" pos="0 0 0.107" size="0.01" contype="1" conaffinity="1" rgba="0.9 0.1 0.1 1"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="motor1" joint="joint1" forcerange="-87 87"/>
    <motor name="motor2" joint="joint2" forcerange="-87 87"/>
    <motor name="motor3" joint="joint3" forcerange="-87 87"/>
    <motor name="motor4" joint="joint4" forcerange="-87 87"/>
    <motor name="motor5" joint="joint5" forcerange="-12 12"/>
    <motor name="motor6" joint="joint6" forcerange="-12 12"/>
    <motor name="motor7" joint="joint7" forcerange="-12 12"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="0 0 0 -1.5707963267948966 0 1.5707963267948966 0.7853981633974483"/>
  </keyframe>
</mujoco>
