<mujoco model="softfinger scene">
  <include file="finger.xml" />
  <asset>
    <texture name="stage_grid" type="2d" file="stage_grid.png" />
    <material name="stage_grid" texture="stage_grid" texuniform="true" texrepeat="20 20" specular="0" shininess="0" reflectance="0" />
  </asset>
  <worldbody>
    <light name="label_light_side" type="directional" pos="0.3 0 0.15" dir="-1 0 0" castshadow="false" diffuse="0.6 0.6 0.6" ambient="0.35 0.35 0.35" specular="0 0 0" />
    <light name="label_light_front" type="directional" pos="0 -0.3 0.15" dir="0 1 0" castshadow="false" diffuse="0.6 0.6 0.6" ambient="0 0 0" specular="0 0 0" />
    <geom name="stage_floor" type="plane" pos="0.095 -0.095 0.075" xyaxes="1 0 0 -0 1 -0" size="0.205 0.205 0.01" material="stage_grid" group="5" contype="0" conaffinity="0" />
    <geom name="stage_wall_x" type="plane" pos="-0.11 -0.095 0.1825" xyaxes="0 -1 0 0 0 -1" size="0.205 0.1075 0.01" material="stage_grid" group="5" contype="0" conaffinity="0" />
    <geom name="stage_wall_y" type="plane" pos="0.095 0.11 0.1825" xyaxes="0 0 -1 1 0 0" size="0.1075 0.205 0.01" material="stage_grid" group="5" contype="0" conaffinity="0" />
    <camera name="overview" pos="0.26916 -0.26916 0.3375" xyaxes="0.707107 0.707107 0 -0.298836 0.298836 0.906308" fovy="26" />
    <light name="stage_key" type="directional" pos="0 0 0.3" dir="-0.628695 0.188608 -0.754434" castshadow="false" diffuse="0.75 0.75 0.75" ambient="0.25 0.25 0.25" specular="0.15 0.15 0.15" active="false" />
    <light name="stage_fill" type="directional" pos="0 0 0.3" dir="0.182574 0.912871 -0.365148" castshadow="false" diffuse="0.3 0.3 0.3" ambient="0 0 0" specular="0.15 0.15 0.15" active="false" />
  </worldbody>
</mujoco>
