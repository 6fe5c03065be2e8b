# deepc_controller profile "m545_2dof": the product problem with boom and dipper active
# (telescope and shovel frozen) -- the recommended profile and the node's built-in defaults.
#
#   deepc_controller --ros-args --params-file config/m545_2dof.yaml -p hankel_file:=hankel.npz
#
# Read by ROS's own parser: keys /**/deepc_controller (any namespace), doubles with a decimal
# point, strings quoted. Sizes and channels (t_ini, n, dt, joints, outputs) are taken from the
# artifact unless set here. What each parameter means: `deepc_controller --help`
# (deepc_ros/core/params.py). Closed-loop results of this profile: docs/results/.
/**/deepc_controller:
  ros__parameters:
    autostart: false
    hankel_file: ""
    # --- channels and sizes: [] / 0 = the artifact's ---
    joints: []
    outputs: []
    t_ini: 0
    n: 0
    dt: 0.0
    pairing: ""
    command_format: "joint_state"
    # --- the problem ---
    problem: "quadratic"
    Q: [1000.0]
    R: [1.0]
    lambda_g: 5.0
    lambda_y: 100000000.0
    lambda_u: 100.0
    lambda_a: 1.0
    u_min: [-0.4]
    u_max: [0.4]
    y_min: []
    y_max: []
    # --- solver ---
    solver: "auto"
    time_limit: 0.045
    blas_threads: 1
    max_iter: 0
    eps_abs: 0.0001
    eps_rel: 0.0001
    refine_eps: 0.0
    # --- data that follow the loop: the artifact's columns nearest to the current trajectory
    # (build the artifact from the whole recording: build_hankel BAG --window :), plus the
    # latest closed-loop columns ---
    online.select: 150
    online.columns: 16
    online.every: 5
    # --- hold of redundant joints (none at 2-DOF) ---
    hold.joints: []
    hold.gain: 0.3
    hold.max_rate: 0.1
    hold.position: []
    # --- safety ---
    stale_timeout: 0.1
    max_fallback_ticks: 5
    max_tracking_error: 1.0
    # --- reference ---
    reference.type: "circle"
    reference.center: [5.5, 0.5]
    reference.radius: 0.5
    reference.period: 20.0
    reference.phase: 0.0
    reference.direction: 1
    reference.lead_in: 5.0
    frame_id: "cabin"
    hardware_id: "m545"
    # --- topics (or remap them) ---
    topics.joint_states: "joint_states"
    topics.shovel_position: "shovel_position"
    topics.commands: "joint_velocity_commands"
    topics.reference: "reference"
    topics.reference_point: "reference_point"
    topics.diagnostics: "/diagnostics"
