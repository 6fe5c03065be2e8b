# Parameters of the m545_sim node (the pymunk M545 stand-in), with their defaults.
# Use: m545_sim --ros-args --params-file config/sim.yaml   (under a namespace too: -r __ns:=/m545)
# Read by ROS's own parser: keys /**/m545_sim (any namespace), doubles with a decimal point,
# strings quoted. What each parameter means: `m545_sim --help`.
# Frames: shovel_position and imu are in the cabin frame (x forward, z up, origin at the
# chassis pitch axis). Nominal pose: shovel at (5.5, 0.5) m; the circle of radius 0.8 m about it
# is inside the 2-DOF workspace (deepc_ros.sim.m545.RECOMMENDED_CIRCLE).
/**/m545_sim:
  ros__parameters:
    # 2: boom and dipper move, telescope and shovel frozen at the values below; 4: all joints.
    dof: 2
    # Frozen telescope stroke [m] (0.0 .. 1.77) and shovel angle [rad] (-2.3 .. 0.64) in 2-DOF.
    # The thesis used shovel 0 deg for data and 45 deg (-0.785 here) for a shifted test.
    telescope_stroke: 0.8
    shovel_angle: 0.0
    # Joint positions at start and reset [rad, rad, m, rad] (boom, dipper, telescope, shovel),
    # e.g. [0.754, 0.026, 0.8, 0.0]; [] = the nominal pose. In 2-DOF the last two are the
    # frozen values.
    initial_pose: []
    # true: advance one 0.05 s period per received command (deterministic closed loops);
    # false: run free at real_time_factor.
    lockstep: false
    # lockstep only: wall seconds without a command before a period with zero command is
    # simulated (so nothing deadlocks). Keep it above the controller's worst compute time.
    lockstep_timeout: 1.0
    # Free-running speed: 1.0 = wall clock, 2.0 = twice as fast, 0.0 = as fast as possible.
    real_time_factor: 1.0
    # Measurement noise of thesis eq. (5.9) on joint_states positions and shovel_position:
    # y + eta * sign(w) * |y|, w ~ N(0, 1). 0.0 = noise free. Velocities stay noise free.
    noise_eta: 0.0
    # Seed of the noise generator: same seed, same commands -> bit-identical trajectory.
    seed: 0
    # Payload in the shovel [kg] (rating 3000.0); adds 0.05 s dead time per tonne.
    load_mass: 0.0
    # Factor on the default valve dead times (boom +0.20/-0.15 s, dipper +0.15/-0.20 s,
    # telescope 0.15 s, shovel 0.10 s; capped at 0.7 s). 0.0 removes the dead time.
    dead_time_scale: 1.0
    # The valves close (zero velocity) this many simulated seconds after the last command.
    watchdog_timeout: 0.25
    # Format of joint_velocity_commands: joint_state (sensor_msgs/JointState, by name) or
    # float64_multi_array (std_msgs/Float64MultiArray, boom, dipper, telescope, shovel).
    command_format: "joint_state"
    # frame_id of shovel_position and imu.
    frame_id: "cabin"
