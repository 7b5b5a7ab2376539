<mujoco model="jaxhybrid_arm">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="0.001" integrator="RK4" gravity="0 0 -9.81"/>
  <default>
    <joint type="hinge" axis="0 0 1" pos="0 0 0" limited="false" damping="0" armature="0.01"/>
    <geom contype="0" conaffinity="0" rgba="0.6 0.6 0.7 1"/>
    <motor ctrllimited="false" gear="1"/>
  </default>
  <worldbody>
    <light name="light" pos="0 0 2" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="1 1 0.01" pos="0 0 -0.3" rgba="0.85 0.85 0.85 1"/>
    <geom name="base_geom" type="cylinder" size="0.06 0.02" pos="0 0 -0.02" rgba="0.3 0.3 0.3 1"/>
    <body name="link1" pos="0 0 0" quat="1 0 0 0">
      <inertial pos="0.0 0.0 0.0" quat="1.0 0.0 0.0 0.0" mass="3.0" diaginertia="0.00354375 0.00354375 0.0030375"/>
      <joint name="joint1"/>
      <geom name="hub1" type="cylinder" size="0.045 0.045" rgba="0.9 0.5 0.1 1"/>
      <body name="link2" pos="0.0 0.0 0.0" quat="0.7071067811865476 0.7071067811865475 0.0 0.0">
        <inertial pos="0.1397 0.0 0.0" quat="0.7071067811865475 0.0 0.7071067811865475 0.0" mass="2.5" diaginertia="0.01726340833333333 0.01726340833333333 0.002"/>
        <joint name="joint2"/>
        <geom name="hub2" type="cylinder" size="0.04 0.04" rgba="0.9 0.5 0.1 1"/>
        <geom name="link2_geom" type="capsule" fromto="0.0 0.0 0.0 0.2794 0.0 0.0" size="0.032"/>
        <body name="link3" pos="0.2794 0.0 0.0" quat="1.0 0.0 0.0 0.0">
          <inertial pos="0.0 0.0 0.0" quat="1.0 0.0 0.0 0.0" mass="2.0" diaginertia="0.001429166666666667 0.001429166666666667 0.0012250000000000002"/>
          <joint name="joint3"/>
          <geom name="hub3" type="cylinder" size="0.035 0.035" rgba="0.9 0.5 0.1 1"/>
          <body name="link4" pos="0.0 0.0 0.0" quat="0.7071067811865476 -0.7071067811865475 0.0 0.0">
            <inertial pos="0.0 0.0 0.1143" quat="1.0 0.0 0.0 0.0" mass="1.5" diaginertia="0.006869745 0.006869745 0.000675"/>
            <joint name="joint4"/>
            <geom name="hub4" type="cylinder" size="0.03 0.03" rgba="0.9 0.5 0.1 1"/>
            <geom name="link4_geom" type="capsule" fromto="0.0 0.0 0.0 0.0 0.0 0.2286" size="0.024"/>
            <body name="link5" pos="0.0 0.0 0.2286" quat="0.7071067811865476 0.7071067811865475 0.0 0.0">
              <inertial pos="0.0 0.0 0.0" quat="1.0 0.0 0.0 0.0" mass="1.0" diaginertia="0.00036458333333333335 0.00036458333333333335 0.00031250000000000006"/>
              <joint name="joint5"/>
              <geom name="hub5" type="cylinder" size="0.025 0.025" rgba="0.9 0.5 0.1 1"/>
              <body name="link6" pos="0.0 0.0 0.0" quat="0.7071067811865476 -0.7071067811865475 0.0 0.0">
                <inertial pos="0.0 0.0 0.04615" quat="1.0 0.0 0.0 0.0" mass="0.5" diaginertia="0.0004049704166666666 0.0004049704166666666 0.0001"/>
                <joint name="joint6"/>
                <geom name="hub6" type="cylinder" size="0.02 0.02" rgba="0.9 0.5 0.1 1"/>
                <geom name="link6_geom" type="capsule" fromto="0.0 0.0 0.0 0.0 0.0 0.0923" size="0.016"/>
                <site name="tool" pos="0.0 0.0 0.0923" quat="1.0 0.0 0.0 0.0" size="0.005"/>
                <geom name="tool_tip" type="sphere" pos="0.0 0.0 0.0923" size="0.01" contype="1" conaffinity="1" rgba="0.9 0.1 0.1 1"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="motor1" joint="joint1"/>
    <motor name="motor2" joint="joint2"/>
    <motor name="motor3" joint="joint3"/>
    <motor name="motor4" joint="joint4"/>
    <motor name="motor5" joint="joint5"/>
    <motor name="motor6" joint="joint6"/>
  </actuator>
  <custom>
    <numeric name="solid_cylinder/link2" data="0.04"/>
    <numeric name="solid_cylinder/link4" data="0.03"/>
    <numeric name="solid_cylinder/link6" data="0.02"/>
    <text name="label/link3.x" data="l_1"/>
    <text name="label/link5.z" data="l_2"/>
    <text name="label/tool.z" data="l_3"/>
  </custom>
  <keyframe>
    <key name="home" qpos="0.0 1.0471975511965976 -3.665191429188092 3.141592653589793 -1.0471975511965976 1.5707963267948966"/>
  </keyframe>
</mujoco>
