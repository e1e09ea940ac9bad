<!--
  intentd_arm: a table-mounted 6-revolute-joint arm for the handover scene, authored for this
  project from primitive geoms (no meshes, nothing adapted from elsewhere).

  Workspace frame (shared with the datasets and the daemon): metres, the user at the origin, +y away
  from the user across the table, +z up, the table top at z = 0. The handover targets lie about
  0.95-1.15 m from the user along +y; the base stands at (0, 1.05, 0), among the targets, facing the
  user (Mitra et al. place the robot about 1 m from the user, symmetric to the targets). Reach from the
  shoulder (0, 1.05, 0.24) is about 0.99 m, so it covers the hand path from y ~ 0.3 m to the targets.

  Joints (in this order for MuJoCo and pinocchio): shoulder_pan (z), shoulder_lift (x), elbow (x),
  wrist_roll (z), wrist_pitch (x), flange_roll (z). At q = 0 the arm points straight up; positive
  shoulder_lift tilts it towards the user (-y).

  The gripper is a fixed parallel jaw with a `gripper` site between the fingertips; the object is
  attached by a weld equality added by the scene builder (intentd.sim_bridge.robot). Inertias are
  explicit (<inertial>, values baked from the geoms at density 700 kg/m^3) because pinocchio does not
  infer them from geoms and gravity compensation depends on them. Arm geoms do not collide.
-->
<mujoco model="intentd_arm">
  <compiler angle="degree" inertiafromgeom="false"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <joint type="hinge" damping="2.0" armature="0.02" limited="true"/>
    <geom contype="0" conaffinity="0"/>
    <position ctrllimited="false" forcelimited="true"/>
  </default>
  <worldbody>
    <!-- pinocchio's MJCF parser takes the first body under <worldbody> as its root and drops that
         body's pose, so a fixed mount at the origin carries the placed base (its mass is irrelevant:
         it is welded to the world). -->
    <body name="table_mount">
      <inertial pos="0 0 0" mass="0.001" diaginertia="1e-6 1e-6 1e-6"/>
    <body name="base" pos="0 1.05 0">
      <inertial pos="0 0 0.05" mass="1.781283" diaginertia="0.0050915 0.0050915 0.0072142"/>
      <geom name="pedestal" type="cylinder" size="0.09 0.05" pos="0 0 0.05" rgba="0.25 0.25 0.28 1"/>
      <body name="shoulder_link" pos="0 0 0.10">
        <inertial pos="0 0 0.07" mass="1.508593" diaginertia="0.00431206 0.00431206 0.00369605"/>
        <joint name="shoulder_pan" axis="0 0 1" range="-170 170"/>
        <geom name="shoulder_housing" type="cylinder" size="0.07 0.07" pos="0 0 0.07" rgba="0.9 0.45 0.1 1"/>
        <body name="upper_arm" pos="0 0 0.14">
          <inertial pos="0 0 0.21" mass="2.137540" diaginertia="0.04233431 0.04233431 0.00211015"/>
          <joint name="shoulder_lift" axis="1 0 0" range="-110 110"/>
          <geom name="upper_arm_link" type="capsule" fromto="0 0 0 0 0 0.42" size="0.045" rgba="0.85 0.85 0.88 1"/>
          <body name="forearm" pos="0 0 0.42">
            <inertial pos="0 0 0.18" mass="1.304081" diaginertia="0.01889037 0.01889037 0.00091831"/>
            <joint name="elbow" axis="1 0 0" range="-160 160"/>
            <geom name="forearm_link" type="capsule" fromto="0 0 0 0 0 0.36" size="0.038" rgba="0.85 0.85 0.88 1"/>
            <body name="wrist_1" pos="0 0 0.36">
              <inertial pos="0 0 0.03" mass="0.161635" diaginertia="9.799118e-05 9.799118e-05 9.900140e-05"/>
              <joint name="wrist_roll" axis="0 0 1" range="-180 180"/>
              <geom name="wrist_1_housing" type="cylinder" size="0.035 0.03" pos="0 0 0.03" rgba="0.9 0.45 0.1 1"/>
              <body name="wrist_2" pos="0 0 0.06">
                <inertial pos="0 0 0.03" mass="0.143676" diaginertia="8.117666e-05 8.117666e-05 7.040100e-05"/>
                <joint name="wrist_pitch" axis="1 0 0" range="-125 125"/>
                <geom name="wrist_2_housing" type="ellipsoid" size="0.035 0.035 0.04" pos="0 0 0.03" rgba="0.3 0.3 0.33 1"/>
                <body name="gripper_body" pos="0 0 0.07">
                  <inertial pos="0 0 0.03646341" quat="0.5 0.5 0.5 0.5" mass="0.13776" diaginertia="0.00030011 0.00018121 0.00014936"/>
                  <joint name="flange_roll" axis="0 0 1" range="-180 180"/>
                  <geom name="palm" type="box" size="0.05 0.02 0.015" pos="0 0 0.015" rgba="0.3 0.3 0.33 1"/>
                  <geom name="finger_left" type="box" size="0.008 0.015 0.04" pos="-0.042 0 0.07" rgba="0.2 0.5 0.9 1"/>
                  <geom name="finger_right" type="box" size="0.008 0.015 0.04" pos="0.042 0 0.07" rgba="0.2 0.5 0.9 1"/>
                  <site name="gripper" pos="0 0 0.08" size="0.01" rgba="1 0 0 1"/>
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
    <position name="shoulder_pan" joint="shoulder_pan" kp="800" kv="40" forcerange="-150 150"/>
    <position name="shoulder_lift" joint="shoulder_lift" kp="800" kv="40" forcerange="-150 150"/>
    <position name="elbow" joint="elbow" kp="500" kv="25" forcerange="-100 100"/>
    <position name="wrist_roll" joint="wrist_roll" kp="60" kv="3" forcerange="-20 20"/>
    <position name="wrist_pitch" joint="wrist_pitch" kp="60" kv="3" forcerange="-20 20"/>
    <position name="flange_roll" joint="flange_roll" kp="30" kv="1.5" forcerange="-10 10"/>
  </actuator>
</mujoco>
