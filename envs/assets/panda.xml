<!-- Franka Emika Panda, 7-DoF, with a parallel-jaw gripper, built from MJX-friendly primitives.
     Kinematics (link offsets, joint axes and limits, home pose) follow Franka's published
     parameters as in mujoco_menagerie's franka_emika_panda/panda.xml; inertias are the
     published masses and centres of mass with diagonal inertias. Link capsules are visual and
     used for signed distances (class "link": no contact); only the hand and the finger pads
     collide, which keeps MJX's contact count low. -->
<mujoco model="panda">
  <default>
    <default class="panda">
      <joint axis="0 0 1" armature="0.1" damping="1" range="-2.8973 2.8973"/>
      <position kp="4500" kv="450" forcerange="-87 87" ctrlrange="-2.8973 2.8973"/>
      <default class="link">
        <geom type="capsule" contype="0" conaffinity="0" group="1" rgba="0.93 0.93 0.95 1" mass="0"/>
      </default>
      <default class="wrist_act">
        <position kp="2000" kv="200" forcerange="-12 12"/>
      </default>
      <default class="pad">
        <geom type="box" contype="1" conaffinity="1" condim="4" friction="1.5 0.02 0.002"
              solref="0.02 1" solimp="0.95 0.99 0.001" priority="1" rgba="0.2 0.2 0.2 1" mass="0"/>
      </default>
      <default class="finger">
        <joint type="slide" axis="0 1 0" range="0 0.04" armature="0.01" damping="100"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="link0" childclass="panda" pos="-0.56 0 0">
      <inertial mass="0.63" pos="-0.041 0 0.05" diaginertia="0.0032 0.0043 0.0047"/>
      <geom name="link0_c" class="link" fromto="-0.04 0 0.03 -0.04 0 0.17" size="0.08"/>
      <body name="link1" gravcomp="1" pos="0 0 0.333">
        <inertial mass="4.97" pos="0.0039 0.0021 -0.0476" diaginertia="0.7034 0.7066 0.0091"/>
        <joint name="joint1"/>
        <geom name="link1_c" class="link" fromto="0 0 -0.17 0 0 -0.02" size="0.065"/>
        <body name="link2" gravcomp="1" quat="1 -1 0 0">
          <inertial mass="0.647" pos="-0.0031 -0.0287 0.0035" diaginertia="0.008 0.0281 0.026"/>
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom name="link2_c" class="link" fromto="0 0 0 0 -0.21 0" size="0.065"/>
          <body name="link3" gravcomp="1" pos="0 -0.316 0" quat="1 1 0 0">
            <inertial mass="3.229" pos="0.0275 0.0393 -0.0665" diaginertia="0.0372 0.0369 0.0108"/>
            <joint name="joint3"/>
            <geom name="link3_c" class="link" fromto="0 0 -0.14 0 0 -0.01" size="0.06"/>
            <geom name="link3_elbow_c" class="link" fromto="0.01 0 0 0.085 0 0" size="0.055"/>
            <body name="link4" gravcomp="1" pos="0.0825 0 0" quat="1 1 0 0">
              <inertial mass="3.588" pos="-0.0532 0.1044 0.0275" diaginertia="0.0259 0.0197 0.0283"/>
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom name="link4_c" class="link" fromto="0 0 0 -0.0825 0.08 0" size="0.06"/>
              <body name="link5" gravcomp="1" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                <inertial mass="1.226" pos="-0.012 0.041 -0.0384" diaginertia="0.0356 0.0294 0.0087"/>
                <joint name="joint5"/>
                <geom name="link5_c" class="link" fromto="0 0.04 -0.27 0 0.04 -0.12" size="0.055"/>
                <geom name="link5_wrist_c" class="link" fromto="0 0.02 -0.12 0 0 -0.01" size="0.05"/>
                <body name="link6" gravcomp="1" quat="1 1 0 0">
                  <inertial mass="1.667" pos="0.0601 -0.0141 -0.0105" diaginertia="0.002 0.0043 0.0054"/>
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom name="link6_c" class="link" fromto="0 0 -0.01 0.088 0 -0.01" size="0.055"/>
                  <body name="link7" gravcomp="1" pos="0.088 0 0" quat="1 1 0 0">
                    <inertial mass="0.735" pos="0.0105 -0.0043 0.0616" diaginertia="0.0125 0.01 0.0048"/>
                    <joint name="joint7"/>
                    <geom name="link7_c" class="link" fromto="0 0 -0.01 0 0 0.07" size="0.05"/>
                    <body name="hand" gravcomp="1" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">
                      <inertial mass="0.73" pos="-0.01 0 0.03" diaginertia="0.001 0.0025 0.0017"/>
                      <geom name="hand_c" type="box" pos="0 0 0.03" size="0.025 0.1 0.028"
                            contype="1" conaffinity="1" rgba="0.93 0.93 0.95 1" mass="0"/>
                      <site name="tcp" pos="0 0 0.0934" size="0.006" rgba="1 0 0 0.6" group="3"/>
                      <camera name="wristview" pos="0.06 0 0.0" xyaxes="0 1 0 1 0 0" fovy="75"/>  <!-- looks along +z: at the fingers -->
                      <!--HAND_ATTACHMENTS-->
                      <body name="left_finger" pos="0 0 0.0584">
                        <inertial mass="0.015" pos="0 0.01 0.03" diaginertia="2.4e-6 2.4e-6 7.5e-7"/>
                        <joint name="finger_joint1" class="finger"/>
                        <geom name="left_pad" class="pad" pos="0 0.0075 0.035" size="0.009 0.0075 0.02"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1">
                        <inertial mass="0.015" pos="0 0.01 0.03" diaginertia="2.4e-6 2.4e-6 7.5e-7"/>
                        <joint name="finger_joint2" class="finger"/>
                        <geom name="right_pad" class="pad" pos="0 0.0075 0.035" size="0.009 0.0075 0.02"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
