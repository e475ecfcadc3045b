<!-- Aliengo (Unitree) written for mcts-gait from published parameters: link lengths, hip offsets,
     masses and inertias of the public description; primitive collision geoms (feet and trunk only)
     so that the model also runs under MJX. Names follow the Unitree convention used by mcts-gait:
     base, {FL,FR,RL,RR}_{hip,thigh,calf}_joint, {FL,FR,RL,RR}_foot. Units SI. -->
<mujoco model="aliengo">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast"/>
  <default>
    <joint damping="0.2" armature="0.01"/>
    <geom contype="0" conaffinity="0" density="0"/>
    <default class="visual">
      <geom group="2" rgba="0.25 0.25 0.28 1"/>
    </default>
    <default class="foot">
      <geom type="sphere" size="0.0265" contype="1" conaffinity="0" condim="3" friction="0.8 0.02 0.01" group="3" rgba="0.1 0.1 0.1 1"/>
    </default>
  </default>
  <worldbody>
    <body name="base" pos="0 0 0.40">
      <freejoint name="root"/>
      <inertial pos="0.008465 0.004045 -0.000763" mass="13.042" diaginertia="0.047968 0.232437 0.251908"/>
      <geom name="trunk" type="box" size="0.3235 0.075 0.056" contype="1" conaffinity="0" group="3" rgba="0.9 0.55 0.1 1"/>
      <site name="imu" size="0.01"/>
      <body name="FL_hip" pos="0.2399 0.0510 0">
        <inertial pos="-0.0206 0.0160 0" mass="1.993" diaginertia="0.002903 0.004907 0.005586"/>
        <joint name="FL_hip_joint" axis="1 0 0" range="-1.2217 1.2217"/>
        <geom class="visual" type="cylinder" size="0.046 0.02" quat="0.7071 0.7071 0 0"/>
        <body name="FL_thigh" pos="0 0.0830 0">
          <inertial pos="-0.0052 -0.0032 -0.0270" mass="0.639" diaginertia="0.005667 0.005847 0.000369"/>
          <joint name="FL_thigh_joint" axis="0 1 0" range="-0.524 3.927"/>
          <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.25" size="0.022"/>
          <body name="FL_calf" pos="0 0 -0.25">
            <inertial pos="0.0027 0 -0.1430" mass="0.207" diaginertia="0.006341 0.006373 0.000039"/>
            <joint name="FL_calf_joint" axis="0 1 0" range="-2.775 -0.646"/>
            <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.25" size="0.013"/>
            <body name="FL_foot" pos="0 0 -0.25">
              <inertial pos="0 0 0" mass="0.06" diaginertia="1.6854e-5 1.6854e-5 1.6854e-5"/>
              <geom class="foot" name="FL_foot"/>
              <site name="FL_foot" size="0.01"/>
            </body>
          </body>
        </body>
      </body>
      <body name="FR_hip" pos="0.2399 -0.0510 0">
        <inertial pos="-0.0206 -0.0160 0" mass="1.993" diaginertia="0.002903 0.004907 0.005586"/>
        <joint name="FR_hip_joint" axis="1 0 0" range="-1.2217 1.2217"/>
        <geom class="visual" type="cylinder" size="0.046 0.02" quat="0.7071 0.7071 0 0"/>
        <body name="FR_thigh" pos="0 -0.0830 0">
          <inertial pos="-0.0052 0.0032 -0.0270" mass="0.639" diaginertia="0.005667 0.005847 0.000369"/>
          <joint name="FR_thigh_joint" axis="0 1 0" range="-0.524 3.927"/>
          <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.25" size="0.022"/>
          <body name="FR_calf" pos="0 0 -0.25">
            <inertial pos="0.0027 0 -0.1430" mass="0.207" diaginertia="0.006341 0.006373 0.000039"/>
            <joint name="FR_calf_joint" axis="0 1 0" range="-2.775 -0.646"/>
            <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.25" size="0.013"/>
            <body name="FR_foot" pos="0 0 -0.25">
              <inertial pos="0 0 0" mass="0.06" diaginertia="1.6854e-5 1.6854e-5 1.6854e-5"/>
              <geom class="foot" name="FR_foot"/>
              <site name="FR_foot" size="0.01"/>
            </body>
          </body>
        </body>
      </body>
      <body name="RL_hip" pos="-0.2399 0.0510 0">
        <inertial pos="0.0206 0.0160 0" mass="1.993" diaginertia="0.002903 0.004907 0.005586"/>
        <joint name="RL_hip_joint" axis="1 0 0" range="-1.2217 1.2217"/>
        <geom class="visual" type="cylinder" size="0.046 0.02" quat="0.7071 0.7071 0 0"/>
        <body name="RL_thigh" pos="0 0.0830 0">
          <inertial pos="-0.0052 -0.0032 -0.0270" mass="0.639" diaginertia="0.005667 0.005847 0.000369"/>
          <joint name="RL_thigh_joint" axis="0 1 0" range="-0.524 3.927"/>
          <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.25" size="0.022"/>
          <body name="RL_calf" pos="0 0 -0.25">
            <inertial pos="0.0027 0 -0.1430" mass="0.207" diaginertia="0.006341 0.006373 0.000039"/>
            <joint name="RL_calf_joint" axis="0 1 0" range="-2.775 -0.646"/>
            <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.25" size="0.013"/>
            <body name="RL_foot" pos="0 0 -0.25">
              <inertial pos="0 0 0" mass="0.06" diaginertia="1.6854e-5 1.6854e-5 1.6854e-5"/>
              <geom class="foot" name="RL_foot"/>
              <site name="RL_foot" size="0.01"/>
            </body>
          </body>
        </body>
      </body>
      <body name="RR_hip" pos="-0.2399 -0.0510 0">
        <inertial pos="0.0206 -0.0160 0" mass="1.993" diaginertia="0.002903 0.004907 0.005586"/>
        <joint name="RR_hip_joint" axis="1 0 0" range="-1.2217 1.2217"/>
        <geom class="visual" type="cylinder" size="0.046 0.02" quat="0.7071 0.7071 0 0"/>
        <body name="RR_thigh" pos="0 -0.0830 0">
          <inertial pos="-0.0052 0.0032 -0.0270" mass="0.639" diaginertia="0.005667 0.005847 0.000369"/>
          <joint name="RR_thigh_joint" axis="0 1 0" range="-0.524 3.927"/>
          <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.25" size="0.022"/>
          <body name="RR_calf" pos="0 0 -0.25">
            <inertial pos="0.0027 0 -0.1430" mass="0.207" diaginertia="0.006341 0.006373 0.000039"/>
            <joint name="RR_calf_joint" axis="0 1 0" range="-2.775 -0.646"/>
            <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.25" size="0.013"/>
            <body name="RR_foot" pos="0 0 -0.25">
              <inertial pos="0 0 0" mass="0.06" diaginertia="1.6854e-5 1.6854e-5 1.6854e-5"/>
              <geom class="foot" name="RR_foot"/>
              <site name="RR_foot" size="0.01"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="FL_hip" joint="FL_hip_joint" ctrlrange="-35.278 35.278"/>
    <motor name="FL_thigh" joint="FL_thigh_joint" ctrlrange="-35.278 35.278"/>
    <motor name="FL_calf" joint="FL_calf_joint" ctrlrange="-44.4 44.4"/>
    <motor name="FR_hip" joint="FR_hip_joint" ctrlrange="-35.278 35.278"/>
    <motor name="FR_thigh" joint="FR_thigh_joint" ctrlrange="-35.278 35.278"/>
    <motor name="FR_calf" joint="FR_calf_joint" ctrlrange="-44.4 44.4"/>
    <motor name="RL_hip" joint="RL_hip_joint" ctrlrange="-35.278 35.278"/>
    <motor name="RL_thigh" joint="RL_thigh_joint" ctrlrange="-35.278 35.278"/>
    <motor name="RL_calf" joint="RL_calf_joint" ctrlrange="-44.4 44.4"/>
    <motor name="RR_hip" joint="RR_hip_joint" ctrlrange="-35.278 35.278"/>
    <motor name="RR_thigh" joint="RR_thigh_joint" ctrlrange="-35.278 35.278"/>
    <motor name="RR_calf" joint="RR_calf_joint" ctrlrange="-44.4 44.4"/>
  </actuator>
</mujoco>
