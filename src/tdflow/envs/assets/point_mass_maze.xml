<!-- Point-mass maze, written for tdflow from the facts in worlds.md §3.1 (the ExORL / FB reach
     world). The suite point_mass world with contacts enabled and a "+" cross of walls that splits
     the 0.6 x 0.6 arena into four rooms joined by 0.10-wide gaps at the arm ends.
     The target geom is visual only (contype = conaffinity = 0); no reward reads it. tdflow.envs.maze
     moves it to the goal of each XML variant; as written it is the `nogoal` variant (off-map). -->
<mujoco model="point mass maze">
  <include file="./common/skybox.xml"/>
  <include file="./common/visual.xml"/>
  <include file="./common/materials.xml"/>

  <!-- No <flag contact="disable"/>: unlike the suite point_mass, the walls must collide. -->
  <option timestep="0.02"/>

  <asset>
    <material name="self2" rgba=".1 .2 .3 1"/>
  </asset>

  <default>
    <joint type="hinge" axis="0 0 1" limited="true" range="-.29 .29" damping="1" armature="0"/>
    <motor gear=".1" ctrlrange="-1 1" ctrllimited="true"/>
    <default class="wall">
      <geom type="box" material="site"/>
    </default>
  </default>

  <worldbody>
    <light name="light" pos="0 0 1"/>
    <camera name="fixed" pos="0 0 .75" quat="1 0 0 0"/>
    <geom name="ground" type="plane" pos="0 0 0" size=".3 .3 .1" material="grid"/>
    <!-- Outer walls (planes, infinite for collision; they coincide with the joint limits). -->
    <geom name="wall_x" type="plane" pos="-.3 0 .02" zaxis="1 0 0" size=".02 .3 .02" material="decoration"/>
    <geom name="wall_y" type="plane" pos="0 -.3 .02" zaxis="0 1 0" size=".3 .02 .02" material="decoration"/>
    <geom name="wall_neg_x" type="plane" pos=".3 0 .02" zaxis="-1 0 0" size=".02 .3 .02" material="decoration"/>
    <geom name="wall_neg_y" type="plane" pos="0 .3 .02" zaxis="0 -1 0" size=".3 .02 .02" material="decoration"/>
    <!-- The cross: world half-sizes (.18, .02, .02) and (.02, .18, .02) after the zaxis rotation. -->
    <geom name="maze_y" class="wall" pos="0 0 .02" zaxis="0 1 0" size=".18 .02 .02"/>
    <geom name="maze_x" class="wall" pos="0 0 .02" zaxis="1 0 0" size=".02 .18 .02"/>

    <body name="pointmass" pos="0 0 .01">
      <camera name="cam0" pos="0 -0.3 0.3" xyaxes="1 0 0 0 0.7 0.7"/>
      <joint name="root_x" type="slide" pos="0 0 0" axis="1 0 0"/>
      <joint name="root_y" type="slide" pos="0 0 0" axis="0 1 0"/>
      <geom name="pointmass" type="sphere" size=".01" material="self" mass=".3"/>
    </body>

    <geom name="target" pos="-1 -1 .01" material="target" type="sphere" size=".015" contype="0" conaffinity="0"/>
  </worldbody>

  <tendon>
    <fixed name="t1">
      <joint joint="root_x" coef="1"/>
      <joint joint="root_y" coef="0"/>
    </fixed>
    <fixed name="t2">
      <joint joint="root_x" coef="0"/>
      <joint joint="root_y" coef="1"/>
    </fixed>
  </tendon>

  <actuator>
    <motor name="t1" tendon="t1"/>
    <motor name="t2" tendon="t2"/>
  </actuator>
</mujoco>
