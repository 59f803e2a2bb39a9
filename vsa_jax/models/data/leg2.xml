<!-- A planar leg over a ground plane, for vsa_jax.models.mjcf with contacts=True.
     A hip body slides vertically (joint hip_z, m, offset from z = 0.65); a thigh and a
     shank hang from it on hinges about -y (hip, knee; angles from the downward vertical,
     counter-clockwise positive seen from +y), each 0.3 m long; a sphere foot (radius
     0.03 m) ends the shank. Only the foot and the plane collide (every other geom is for
     display). With hip = knee = 0 the foot's lowest point is 0.02 m above the plane.
     The foot's solimp starts the contact at an impedance of 1e-4 (MuJoCo's default
     starts at 0.9) and its priority makes its solimp the contact's (not a mix with the
     plane's), so the contact force, and with it the acceleration, rises continuously
     from zero at touchdown; the impedance reaches dmax = 0.95 over 0.01 m of penetration. SI units. -->
<mujoco model="leg2">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.002" gravity="0 0 -9.81"/>
  <worldbody>
    <geom name="ground" type="plane" size="2 2 0.1" contype="1" conaffinity="1"/>
    <body name="torso" pos="0 0 0.65">
      <joint name="hip_z" type="slide" axis="0 0 1" damping="0.1"/>
      <inertial pos="0 0 0" mass="1.0" diaginertia="0.004 0.004 0.004"/>
      <geom type="box" size="0.05 0.05 0.03" contype="0" conaffinity="0"/>
      <body name="thigh" pos="0 0 0">
        <joint name="hip" type="hinge" axis="0 -1 0" damping="0.02"/>
        <inertial pos="0 0 -0.15" mass="0.4" diaginertia="0.003 0.003 0.0003"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.02" contype="0" conaffinity="0"/>
        <body name="shank" pos="0 0 -0.3">
          <joint name="knee" type="hinge" axis="0 -1 0" damping="0.02"/>
          <inertial pos="0 0 -0.15" mass="0.3" diaginertia="0.0025 0.0025 0.0002"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.015" contype="0" conaffinity="0"/>
          <geom name="foot" type="sphere" pos="0 0 -0.3" size="0.03" contype="1" conaffinity="1" priority="1"
                solimp="0.0001 0.95 0.01 0.5 2" solref="0.02 1" friction="1 0.005 0.0001"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
