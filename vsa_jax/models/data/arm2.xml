<!-- A planar two-link arm hanging in the x-z plane, for vsa_jax.models.mjcf.
     Joint angles are measured from the downward vertical, counter-clockwise positive
     seen from +y (hinge axis -y): the hand is at (l1 sin q1 + l2 sin(q1 + q2),
     -l1 cos q1 - l2 cos(q1 + q2)). Links: mass m, COM lc from the proximal joint,
     inertia I about the COM (hinge axis), length l. The geoms are for display only
     (no contacts); the explicit inertials set the mass properties. SI units. -->
<mujoco model="arm2">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.002" gravity="0 0 -9.81"/>
  <worldbody>
    <body name="upper_arm" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 -1 0" damping="0.02"/>
      <inertial pos="0 0 -0.15" mass="0.6" diaginertia="0.006 0.006 0.0005"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.02" contype="0" conaffinity="0"/>
      <body name="forearm" pos="0 0 -0.3">
        <joint name="elbow" type="hinge" axis="0 -1 0" damping="0.01"/>
        <inertial pos="0 0 -0.12" mass="0.3" diaginertia="0.002 0.002 0.0002"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.25" size="0.015" contype="0" conaffinity="0"/>
        <site name="hand" pos="0 0 -0.25"/>
      </body>
    </body>
  </worldbody>
</mujoco>
