<!-- The spherical arm of Yoshida & Ayusawa, section 3.1: five ball joints in a serial chain.
     Base joint at the origin; each link is 0.2 m long along its z axis and carries the next joint at
     its tip; m = 3.0 kg, CoM 0.1 m along z, I_c = diag(11.2, 11.2, 2.4)e-3 kg m^2. No gravity, no
     contacts, no armature or damping. "ee" is a site at the tip of link 5 (0.2 m along its z axis). -->
<mujoco model="spherical_arm">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option gravity="0 0 0" timestep="0.002"/>
  <default>
    <joint type="ball" armature="0" damping="0" stiffness="0" frictionloss="0" limited="false"/>
    <geom contype="0" conaffinity="0" density="0"/>
    <default class="link">
      <geom type="cylinder" size="0.02" fromto="0 0 0 0 0 0.2" rgba="0.6 0.6 0.7 1"/>
    </default>
    <default class="joint_ball">
      <geom type="sphere" size="0.05" rgba="0.9 0.5 0.2 1"/>
    </default>
  </default>
  <worldbody>
    <body name="link1" pos="0 0 0">
      <joint name="joint1"/>
      <inertial pos="0 0 0.1" mass="3.0" diaginertia="0.0112 0.0112 0.0024"/>
      <geom class="joint_ball"/>
      <geom class="link"/>
      <body name="link2" pos="0 0 0.2">
        <joint name="joint2"/>
        <inertial pos="0 0 0.1" mass="3.0" diaginertia="0.0112 0.0112 0.0024"/>
        <geom class="joint_ball"/>
        <geom class="link"/>
        <body name="link3" pos="0 0 0.2">
          <joint name="joint3"/>
          <inertial pos="0 0 0.1" mass="3.0" diaginertia="0.0112 0.0112 0.0024"/>
          <geom class="joint_ball"/>
          <geom class="link"/>
          <body name="link4" pos="0 0 0.2">
            <joint name="joint4"/>
            <inertial pos="0 0 0.1" mass="3.0" diaginertia="0.0112 0.0112 0.0024"/>
            <geom class="joint_ball"/>
            <geom class="link"/>
            <body name="link5" pos="0 0 0.2">
              <joint name="joint5"/>
              <inertial pos="0 0 0.1" mass="3.0" diaginertia="0.0112 0.0112 0.0024"/>
              <geom class="joint_ball"/>
              <geom class="link"/>
              <site name="ee" pos="0 0 0.2" size="0.01" rgba="0.2 0.8 0.2 1"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
