<mujoco model="softfinger scene">
  <include file="finger.xml" />
  <worldbody>
    <light name="label_light_side" type="directional" pos="0.3 0 0.15" dir="-1 0 0" castshadow="false" diffuse="0.6 0.6 0.6" ambient="0.35 0.35 0.35" specular="0 0 0" />
    <light name="label_light_front" type="directional" pos="0 -0.3 0.15" dir="0 1 0" castshadow="false" diffuse="0.6 0.6 0.6" ambient="0 0 0" specular="0 0 0" />
    <camera name="overview" pos="0.2 -0.2 0.23" xyaxes="0.707107 0.707107 -0 -0.19245 0.19245 0.96225" fovy="50" />
  </worldbody>
</mujoco>
