<!--
  KUKA LBR iiwa 7 R800 with a flat tray on the flange and a free ball.
  Written for nonprehensile from the public numbers in shared/robots/iiwa7.md (frames, limits,
  CAD-derived masses scaled to KUKA's 23.9 kg, capsule envelopes). SI units, quaternions w x y z.
  Every joint turns about its local +z; link k's frame is the frame of joint k at q = 0.
  Velocity limits live in nonprehensile/robots.py (MJCF has no field for them).
-->
<mujoco model="iiwa7_tray">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <joint damping="0" armature="0"/>
    <geom contype="1" conaffinity="1" condim="3" friction="0.8 0.005 0.0001" rgba="0.9 0.45 0.1 1"/>
  </default>
  <worldbody>
    <body name="link0" pos="0 0 0">
      <inertial pos="-0.0129 0 0.0700" mass="4.8557" fullinertia="0.017839 0.022294 0.021334 0 0.000781 0"/>
      <geom name="link0_cyl" type="cylinder" fromto="0 0 0 0 0 0.1575" size="0.104"/>
      <geom name="link0_box" type="box" pos="-0.0915 0 0.076" size="0.0215 0.076 0.076"/>
      <body name="link1" pos="0 0 0.1575" quat="1 0 0 0">
        <joint name="joint1" axis="0 0 1" range="-2.96706 2.96706" actuatorfrcrange="-176 176" armature="1.84"/>
        <inertial pos="0 -0.0348 0.1133" mass="3.3940" fullinertia="0.021383 0.020403 0.007563 0 0 0.003797"/>
        <geom name="link1_cap" type="capsule" fromto="0 -0.008 0.021 0 -0.039 0.183" size="0.080"/>
        <body name="link2" pos="0 0 0.1825" quat="0 0 0.707107 0.707107">
          <joint name="joint2" axis="0 0 1" range="-2.09440 2.09440" actuatorfrcrange="-176 176" armature="4.45"/>
          <inertial pos="0 0.0869 0.0293" mass="4.0320" fullinertia="0.031697 0.009666 0.030080 0 0 0.005889"/>
          <geom name="link2_cap" type="capsule" fromto="0 0 0.041 0 0.143 0" size="0.080"/>
          <body name="link3" pos="0 0.1845 0" quat="0 0 0.707107 0.707107">
            <joint name="joint3" axis="0 0 1" range="-2.96706 2.96706" actuatorfrcrange="-110 110" armature="3.24"/>
            <inertial pos="0 0.0348 0.1463" mass="3.3940" fullinertia="0.021383 0.020403 0.007563 0 0 -0.003797"/>
            <geom name="link3_cap" type="capsule" fromto="0 0.006 0.026 0 0.041 0.217" size="0.080"/>
            <body name="link4" pos="0 0 0.2155" quat="0.707107 0.707107 0 0">
              <joint name="joint4" axis="0 0 1" range="-2.09440 2.09440" actuatorfrcrange="-110 110" armature="1.82"/>
              <inertial pos="0 0.0869 0.0293" mass="4.0320" fullinertia="0.031695 0.009665 0.030079 0 0 0.005889"/>
              <geom name="link4_cap" type="capsule" fromto="0 0 0.041 0 0.143 0" size="0.080"/>
              <body name="link5" pos="0 0.1845 0" quat="0 0 0.707107 0.707107">
                <joint name="joint5" axis="0 0 1" range="-2.96706 2.96706" actuatorfrcrange="-110 110" armature="1.39"/>
                <inertial pos="0 0.0298 0.0993" mass="1.5292" fullinertia="0.008485 0.007136 0.003848 0 0 -0.002806"/>
                <geom name="link5_cap" type="capsule" fromto="0 0 0.019 0 0.040 0.205" size="0.072"/>
                <body name="link6" pos="0 0 0.2155" quat="0.707107 0.707107 0 0">
                  <joint name="joint6" axis="0 0 1" range="-2.09440 2.09440" actuatorfrcrange="-40 40" armature="1.40"/>
                  <inertial pos="0 0.0050 0.0003" mass="2.4036" fullinertia="0.007067 0.004629 0.006804 0 0 0.000311"/>
                  <geom name="link6_cap" type="capsule" fromto="0 -0.016 -0.001 0 0.022 -0.001" size="0.079"/>
                  <body name="link7" pos="0 0.081 0" quat="0 0 0.707107 0.707107">
                    <joint name="joint7" axis="0 0 1" range="-3.05433 3.05433" actuatorfrcrange="-40 40" armature="1.39"/>
                    <inertial pos="0 0 0.0238" mass="0.2595" fullinertia="0.000171 0.000171 0.000299 0 0 0"/>
                    <geom name="link7_cyl" type="cylinder" fromto="0 0 0 0 0 0.045" size="0.052"/>
                    <!-- The tray's frame is the centre of its top face: the flange is at z = 0.045 and the
                         disc is 0.02 m thick, so the frame sits 0.065 m above link 7's origin. -->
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
    <!-- The capsules of links 5 and 7 overlap for |q6| > 1.8 rad, which the real wrist reaches freely. -->
    <exclude body1="link5" body2="link7"/>
  </contact>
</mujoco>
