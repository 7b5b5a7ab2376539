<mujoco model="ur5e">
  <!-- Universal Robots UR5e, standard Denavit-Hartenberg frames.
       Kinematics: Universal Robots, "DH parameters for calculations of kinematics and dynamics" (UR5e):
         d = (0.1625, 0, 0, 0.1333, 0.0997, 0.0996) m, a = (0, -0.425, -0.3922, 0, 0, 0) m,
         alpha = (pi/2, 0, 0, pi/2, -pi/2, 0). Body link_i is DH frame i-1 turned by its joint; the next body
         sits at Tz(d_i) Tx(a_i) Rx(alpha_i); the site "tool" is DH frame 6 (the tool flange).
       Masses and centres of mass: the same UR table (masses 3.761, 8.058, 2.846, 1.37, 1.3, 0.365 kg, COMs in DH
         frame i), written here in the body frames (COM_body = (a_i, 0, d_i) + Rx(alpha_i) COM_i).
       Inertias about the COM: the ur_description estimates (as in MuJoCo Menagerie's universal_robots_ur5e),
         principal axes along DH frame i with the long axis along the link (links 2, 3) or the joint axis.
       Armature 0.01 kg m^2 and zero damping as jaxhybrid's paper arm; no meshes (capsules for pictures).
       Rated limits: Universal Robots, "UR5e technical specifications": joint ranges +-360 deg (the elbow
         +-180 deg, as MuJoCo Menagerie's universal_robots_ur5e limits it), joint speeds 180 deg/s, rated torques
         150 N m (size-3 joints: base, shoulder, elbow) and 28 N m (size-1 wrists), as Menagerie's forcerange;
         the speeds as <numeric name="velocity_limit/JOINT"> (MJCF has no speed limit; jaxhybrid reads them). -->
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="RK4" gravity="0 0 -9.81"/>
  <default>
    <joint type="hinge" axis="0 0 1" damping="0" armature="0.01"/>
    <geom contype="0" conaffinity="0" rgba="0.7 0.7 0.75 1"/>
    <motor ctrllimited="false" gear="1"/>
  </default>
  <custom>
    <numeric name="velocity_limit/shoulder_pan" data="3.141592653589793"/>
    <numeric name="velocity_limit/shoulder_lift" data="3.141592653589793"/>
    <numeric name="velocity_limit/elbow" data="3.141592653589793"/>
    <numeric name="velocity_limit/wrist_1" data="3.141592653589793"/>
    <numeric name="velocity_limit/wrist_2" data="3.141592653589793"/>
    <numeric name="velocity_limit/wrist_3" data="3.141592653589793"/>
  </custom>
  <worldbody>
    <light name="light" pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="2 2 0.01" pos="0 0 0" rgba="0.85 0.85 0.85 1"/>

    <body name="base" pos="0 0 0">
      <geom name="base_geom" type="cylinder" size="0.075 0.04" pos="0 0 0.04" rgba="0.3 0.3 0.3 1"/>
      <body name="shoulder_link" pos="0.0 0.0 0.0" quat="1 0 0 0">
        <inertial pos="0.0 -0.00193 0.13689" quat="1 1 0 0" mass="3.761" diaginertia="0.0102675 0.00666 0.0102675"/>
        <joint name="shoulder_pan" range="-6.283185307179586 6.283185307179586"/>
        <geom type="cylinder" size="0.05 0.06" rgba="0.2 0.4 0.8 1"/>
        <geom type="capsule" fromto="0 0 0 0.0 0.0 0.1625" size="0.04"/>
        <body name="upper_arm_link" pos="0.0 0.0 0.1625" quat="1 1 0 0">
          <inertial pos="-0.2125 0.0 0.11336" quat="1 0 0 0" mass="8.058" diaginertia="0.0151074 0.133886 0.133886"/>
          <joint name="shoulder_lift" range="-6.283185307179586 6.283185307179586"/>
          <geom type="cylinder" size="0.05 0.06" rgba="0.2 0.4 0.8 1"/>
          <geom type="capsule" fromto="0 0 0 -0.425 0.0 0.0" size="0.04"/>
          <body name="forearm_link" pos="-0.425 0.0 0.0" quat="1 0 0 0">
            <inertial pos="-0.2422 0.0 0.0265" quat="1 0 0 0" mass="2.846" diaginertia="0.004095 0.0311796 0.0311796"/>
            <joint name="elbow" range="-3.141592653589793 3.141592653589793"/>
            <geom type="cylinder" size="0.05 0.06" rgba="0.2 0.4 0.8 1"/>
            <geom type="capsule" fromto="0 0 0 -0.3922 0.0 0.0" size="0.04"/>
            <body name="wrist_1_link" pos="-0.3922 0.0 0.0" quat="1 0 0 0">
              <inertial pos="0.0 -0.01634 0.1315" quat="1 1 0 0" mass="1.37" diaginertia="0.0025599 0.0021942 0.0025599"/>
              <joint name="wrist_1" range="-6.283185307179586 6.283185307179586"/>
              <geom type="cylinder" size="0.05 0.06" rgba="0.2 0.4 0.8 1"/>
              <geom type="capsule" fromto="0 0 0 0.0 0.0 0.1333" size="0.04"/>
              <body name="wrist_2_link" pos="0.0 0.0 0.1333" quat="1 1 0 0">
                <inertial pos="0.0 0.01634 0.0979" quat="1 -1 0 0" mass="1.3" diaginertia="0.0025599 0.0021942 0.0025599"/>
                <joint name="wrist_2" range="-6.283185307179586 6.283185307179586"/>
                <geom type="cylinder" size="0.05 0.06" rgba="0.2 0.4 0.8 1"/>
                <geom type="capsule" fromto="0 0 0 0.0 0.0 0.0997" size="0.04"/>
                <body name="wrist_3_link" pos="0.0 0.0 0.0997" quat="1 -1 0 0">
                  <inertial pos="0.0 0.0 0.098441" quat="1 0 0 0" mass="0.365" diaginertia="9.89041e-05 9.89041e-05 0.0001321"/>
                  <joint name="wrist_3" range="-6.283185307179586 6.283185307179586"/>
                  <geom type="cylinder" size="0.05 0.06" rgba="0.2 0.4 0.8 1"/>
                  <geom type="capsule" fromto="0 0 0 0.0 0.0 0.0996" size="0.04"/>
                  <site name="tool" pos="0.0 0.0 0.0996" quat="1 0 0 0" size="0.005"/>
                  <geom name="tool_tip" type="sphere" pos="0.0 0.0 0.0996" size="0.01" contype="1" conaffinity="1" rgba="0.9 0.1 0.1 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder_pan" joint="shoulder_pan" forcerange="-150 150"/>
    <motor name="shoulder_lift" joint="shoulder_lift" forcerange="-150 150"/>
    <motor name="elbow" joint="elbow" forcerange="-150 150"/>
    <motor name="wrist_1" joint="wrist_1" forcerange="-28 28"/>
    <motor name="wrist_2" joint="wrist_2" forcerange="-28 28"/>
    <motor name="wrist_3" joint="wrist_3" forcerange="-28 28"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="0 -1.5707963267948966 1.5707963267948966 -1.5707963267948966 -1.5707963267948966 0"/>
  </keyframe>
</mujoco>
