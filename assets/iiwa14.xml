<!--
  KUKA LBR iiwa 14 R820 with a flat tray on the flange and a free ball.
  Written for nonprehensile from the public numbers in shared/robots/iiwa14.md (Drake-style frames,
  Drake's link masses, capsules fitted to the link envelope, identified viscous friction as joint
  damping, armature from gear ratios and rotor inertias). SI units, quaternions w x y z.
  Velocity limits live in nonprehensile/robots.py (MJCF has no field for them).
-->
<mujoco model="iiwa14_tray">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <joint damping="0" armature="0"/>
    <geom contype="1" conaffinity="1" condim="3" friction="0.8 0.005 0.0001" rgba="0.9 0.45 0.1 1"/>
  </default>
  <worldbody>
    <body name="link0" pos="0 0 0">
      <inertial pos="-0.1 0 0.07" mass="5.0" diaginertia="0.05 0.06 0.03"/>
      <geom name="link0_cap" type="capsule" fromto="-0.015 0 -0.011 -0.015 0 0.151" size="0.137"/>
      <body name="link1" pos="0 0 0.1575" quat="1 0 0 0">
        <joint name="joint1" axis="0 0 1" range="-2.96706 2.96706" actuatorfrcrange="-320 320" armature="3.38" damping="0.24"/>
        <inertial pos="0 -0.03 0.12" mass="5.76" diaginertia="0.033 0.0333 0.0123"/>
        <geom name="link1_cap" type="capsule" fromto="0 -0.015 0.006 0 -0.015 0.210" size="0.101"/>
        <body name="link2" pos="0 0 0.2025" quat="0 0 0.707107 0.707107">
          <joint name="joint2" axis="0 0 1" range="-2.09440 2.09440" actuatorfrcrange="-320 320" armature="3.38" damping="0.37"/>
          <inertial pos="0.0003 0.059 0.042" mass="6.35" diaginertia="0.0305 0.011 0.0304"/>
          <geom name="link2_cap" type="capsule" fromto="0 -0.005 0.032 0 0.230 0.032" size="0.100"/>
          <body name="link3" pos="0 0.2045 0" quat="0 0 0.707107 0.707107">
            <joint name="joint3" axis="0 0 1" range="-2.96706 2.96706" actuatorfrcrange="-176 176" armature="3.38" damping="0.11"/>
            <inertial pos="0 0.03 0.13" mass="3.5" diaginertia="0.025 0.0238 0.0076"/>
            <geom name="link3_cap" type="capsule" fromto="0 0.023 -0.008 0 0.023 0.212" size="0.091"/>
            <body name="link4" pos="0 0 0.2155" quat="0.707107 0.707107 0 0">
              <joint name="joint4" axis="0 0 1" range="-2.09440 2.09440" actuatorfrcrange="-176 176" armature="3.38" damping="0.10"/>
              <inertial pos="0 0.067 0.034" mass="3.5" diaginertia="0.017 0.006 0.0164"/>
              <geom name="link4_cap" type="capsule" fromto="0 0.010 0.023 0 0.195 0.023" size="0.091"/>
              <body name="link5" pos="0 0.1845 0" quat="0 0 0.707107 0.707107">
                <joint name="joint5" axis="0 0 1" range="-2.96706 2.96706" actuatorfrcrange="-110 110" armature="1.32" damping="0.10"/>
                <inertial pos="0.0001 0.021 0.076" mass="3.5" diaginertia="0.01 0.0087 0.00449"/>
                <geom name="link5_cap" type="capsule" fromto="0 0.016 -0.005 0 0.016 0.222" size="0.084"/>
                <body name="link6" pos="0 0 0.2155" quat="0.707107 0.707107 0 0">
                  <joint name="joint6" axis="0 0 1" range="-2.09440 2.09440" actuatorfrcrange="-40 40" armature="1.16" damping="0.12"/>
                  <inertial pos="0 0.0006 0.0004" mass="1.8" diaginertia="0.0049 0.0047 0.0036"/>
                  <!-- The published envelope runs to y = 0.101 (+ 0.076): its cap would stand 3 cm above the tray's top
                       face (y = 0.146 here) and lift a ball resting at the tray's centre. Shortened to end under the
                       tray (y 0.045 + 0.076 < 0.126, its underside); link 7's cylinder covers the flange between. -->
                  <geom name="link6_cap" type="capsule" fromto="0 -0.031 -0.005 0 0.045 -0.005" size="0.076"/>
                  <body name="link7" pos="0 0.081 0" quat="0 0 0.707107 0.707107">
                    <joint name="joint7" axis="0 0 1" range="-3.05433 3.05433" actuatorfrcrange="-40 40" armature="1.16" damping="0.10"/>
                    <inertial pos="0 0 0.02" mass="1.2" diaginertia="0.001 0.001 0.001"/>
                    <geom name="link7_cyl" type="cylinder" fromto="0 0 -0.01 0 0 0.045" size="0.052"/>
                    <!-- The tray's frame is the centre of its top face (flange at z = 0.045, disc 0.02 m thick). -->
                    <body name="tray" pos="0 0 0.065">
                      <inertial pos="0 0 -0.01" mass="0.4" diaginertia="0.0022633 0.0022633 0.0045"/>
                      <geom name="tray" type="cylinder" pos="0 0 -0.01" size="0.15 0.01" rgba="0.75 0.75 0.8 1"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="ball" pos="2.5 0 1.2">
      <freejoint name="ball"/>
      <inertial pos="0 0 0" mass="0.1" diaginertia="6.4e-5 6.4e-5 6.4e-5"/>
      <geom name="ball" type="sphere" size="0.04" rgba="0.1 0.6 0.95 1"/>
    </body>
  </worldbody>
  <contact>
    <exclude body1="link0" body2="link1"/>
    <exclude body1="link1" body2="link2"/>
    <exclude body1="link2" body2="link3"/>
    <exclude body1="link3" body2="link4"/>
    <exclude body1="link4" body2="link5"/>
    <exclude body1="link5" body2="link6"/>
    <exclude body1="link6" body2="link7"/>
    <exclude body1="link7" body2="tray"/>
    <exclude body1="link6" body2="tray"/>
    <exclude body1="link0" body2="link2"/>
    <exclude body1="link0" body2="link3"/>
    <exclude body1="link1" body2="link3"/>
    <exclude body1="link3" body2="link5"/>
    <exclude body1="link4" body2="link7"/>
    <exclude body1="link5" body2="link7"/>
    <exclude body1="link5" body2="tray"/>
  </contact>
</mujoco>
