# Parameters of the `excitation` node (defaults; ros2 run deepc_ros excitation --ros-args
# --params-file config/excitation.yaml; under a namespace too: -r __ns:=/m545). Keys
# /**/excitation (any namespace), strings quoted, doubles with a decimal point; a commented-out
# array is unset (the default in its comment). `excitation --help` lists every parameter.
# The signal follows thesis section 5.2.1 / Fig. 5.3: a slowly changing offset (a target
# position wandering over the box), sines of slowly varying frequency, a band-wide chirp and
# marginal low-pass noise, then a box guard, second-order smoothing and the velocity limit.
# Units: rad, rad/s (m, m/s for the telescope), s, Hz.
/**/excitation:
  ros__parameters:
    joints: ["boom", "dipper"]      # excited joints, in command order; 4-DOF: add telescope, shovel
    command_format: "joint_state"   # or float64_multi_array (values in `joints` order)
    rate: 20.0                      # commands per second on ROS time (publish_on: timer)
    publish_on: "timer"             # joint_states: one command per new joint state (lockstep sim)
    duration: 60.0                  # s, ramps and the 1 s zero tail included
    ramp: 3.0                       # s ramp in and out
    seed: 0                         # same seed, same signal
    # amplitude: [0.08, 0.12]       # velocity amplitude per joint; unset: boom 0.08, dipper 0.12,
    #                               # telescope 0.12, shovel 0.2
    f_min: 0.05                     # Hz, lowest excitation frequency
    f_max: 0.5                      # Hz, highest (valve bandwidth ~0.5 Hz; chassis modes 1-2 Hz)
    n_sines: 2                      # frequency-modulated sines per joint
    chirp_share: 0.35               # fraction of the amplitude in the f_min..f_max chirp
    chirp_period: 24.0              # s per sweep up and down
    noise: 0.05                     # "marginal" noise: std as a fraction of the amplitude
    noise_cutoff: 2.0               # Hz, low-pass of that noise
    offset_gain: 0.3                # 1/s, pull towards the wandering target position
    offset_segment: [6.0, 14.0]     # s, duration range of one move of the target
    coverage: 1.0                   # fraction of the inner box the targets reach
    # box_center: [0.75, 0.03]      # box centre; unset: the joint positions at start
    # box_half_width: [0.25, 0.35]  # unset: boom 0.25, dipper 0.35, telescope 0.4, shovel 0.5
    # box_lower: [0.5, -0.3]        # absolute box corners (both or neither) instead
    # box_upper: [1.0, 0.4]
    margin: 0.2                     # guard band at each box edge, fraction of the box width
    return_speed: 0.6               # push back at the edge, fraction of the amplitude
    lookahead: 0.8                  # s of commands in flight (valve dead time up to 0.7 s)
    # velocity_limit: [0.25, 0.35]  # never exceeded; unset: boom 0.25, dipper 0.35,
    #                               # telescope 0.35, shovel 0.5
    smoothing_cutoff: 1.2           # Hz, second-order smoothing of the command (bounded jerk)
    # waypoints: [0.6, -0.2, 0.9, 0.3]  # joint targets visited in turn, rows of len(joints)
    # region: [4.5, 6.5, -0.5, 1.5]     # shovel x_min, x_max, z_min, z_max (m) to stay in
    stale_timeout: 0.5              # s; older joint states -> zero command
    exit_when_done: true            # the process ends when the excitation is over
    topics.joint_states: "joint_states"
    topics.shovel_position: "shovel_position"
    topics.commands: "joint_velocity_commands"
