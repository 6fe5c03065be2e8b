# deepc_controller for the M545 with boom and dipper active (2-DOF), telescope and shovel frozen.
# Use: deepc_controller --ros-args --params-file config/m545_2dof.yaml -p hankel_file:=FILE.npz
# Doubles keep a decimal point (rclpy refuses 1 for a double parameter); .inf is infinity.
# t_ini, n, dt, joints (= artifact inputs) and outputs must match the Hankel artifact, or
# configure fails naming the field. The DeePC and solver values below are the pipeline's
# (deepc_ros/tools/pipeline.py, CONTROLLER_DEFAULTS[2], checked by test_deepc_controller.py):
# on the simulator, 45 ms deadline, 2-core machine, they track circles of R 0.4-0.8 m with
# c_prec 0.011-0.048 m (README, measured results). Build the artifact with the same t_ini/n
# (build_hankel --t-ini 10 --n 20).
deepc_controller:
  ros__parameters:
    # Configure and activate at start-up (unattended runs); false: drive the lifecycle.
    autostart: false
    # Hankel artifact written by build_hankel (required).
    hankel_file: ""
    # Active joints = DeePC inputs, in command order (JointState names / array order).
    joints: [boom, dipper]
    # DeePC outputs: shovel x and z in the cabin frame (required) and optionally joint angles;
    # a joint output has no Cartesian reference and is held at its current value.
    outputs: [x, z]
    # Command message: joint_state (names + velocities) or float64_multi_array (joints order,
    # the ros2_control forward-command convention).
    command_format: joint_state
    # Row convention of the artifact: same = y_k measured before u_k acts (build_hankel);
    # next = y_k measured one period after u_k (data recorded as y_k = sim.step(u_k)).
    pairing: same

    # --- DeePC (thesis eq. 6.3; DeePCConfig fields of the same name) ---
    t_ini: 10          # past horizon [periods] (the delay rule says 20-25; README for why 10)
    n: 20              # prediction horizon [periods]
    dt: 0.05           # control period [s] (20 Hz)
    Q: [1000.0]        # output weight, one value (times I) or one per output
    R: [1.0]           # input weight, one value or one per joint
    lambda_g: 1.0      # ||g||_1 regularization (thesis sweet spot ~1000 with real noise)
    lambda_y: 100000.0 # ||sigma||_1 slack on y_ini (.inf = hard constraint)
    sigma_norm: l1     # l1 = thesis (6.3); l2 = lambda_y ||sigma||^2, a changed
                       # problem for noisy outputs (eta 0.02: lambda_y 3e3, README)
    g_norm: l1         # l1 = thesis (6.3); l2 = lambda_g ||g||^2 (quadratic regularization,
                       # a changed problem; README, noise results)
    rate_norm: inf     # inf = thesis (6.3); l2 = lambda_u ||du_k||^2, lambda_a ||a_k||^2 (a
                       # changed problem). With sigma_norm, g_norm and rate_norm all l2 and
                       # solver dense every solve is exact in ~1 ms (README, quadratic problem;
                       # deepc_demo --problem quadratic uses lambda_g 3 (2-DOF) / 0.5
                       # (4-DOF), lambda_y 1e8, lambda_u 100, lambda_a 1)
    lambda_u: 10.0     # input slew rate ||du_k||_inf (6.1): smoother commands
    lambda_a: 1.0      # output acceleration ||a_k||_inf (6.2): less 1-2 Hz chassis motion
    u_min: [-0.4]      # joint velocity limits [rad/s]; one value or one per joint
    u_max: [0.4]
    # y_min: [4.5, -0.5]   # optional output bounds [m], one value or one per output
    # y_max: [6.5, 1.5]
    time_limit: 0.045  # solver budget per tick [s] (of the 50 ms period); 0.0 = no deadline
    # Solver (other DeePCConfig fields keep their package defaults unless set). osqp = the
    # sparse ADMM formulation: solves to eps 1e-4, then refines towards refine_eps in the time
    # left (so it uses most of time_limit; 0.0 = off); OSQP's polish (polish: true) is skipped
    # while time_limit is set, since it does not check the deadline. dense = the exact
    # interior-point + certified active-set solver (the node's default; 40-60 ms on this data,
    # so it times out on 2-core machines: with this file's earlier weights, T_ini 20, lambda_g
    # 30, lambda_a 10, at 40 ms the sample bag gave c_prec 0.56 m dense, 0.33 m osqp).
    solver: osqp
    eps_abs: 1.0e-4
    eps_rel: 1.0e-4
    refine_eps: 1.0e-5

    # --- online data update (core/online.py; README, the controller) ---
    online:
      window: 0          # samples of the latest closed loop whose Hankel columns join the
                         # artifact's (>= t_ini + n; 0 = off). deepc_demo --problem quadratic:
                         # t_ini + n + 15 (45 at t_ini 10, n 20), with the all-quadratic
                         # problem (a rebuild takes ~5 ms there)
      every: 5           # rebuild the problem every this many ticks

    # --- safety ---
    stale_timeout: 0.1     # inputs older than this [s] (2 periods) -> zero command, ERROR
    max_fallback_ticks: 5  # ticks that may reuse the last plan after a solver time-out/failure
    max_tracking_error: 1.0  # [m] shovel-reference distance that stops the loop (zero
                             # command, ERROR) until deactivate/activate; 0.0 = off

    # --- reference ---
    reference:
      type: circle         # circle (built in) or topic (stamped nav_msgs/Path on `reference`)
      center: [5.5, 0.5]   # [x, z] cabin frame [m]; inside the 2-DOF workspace
      radius: 0.5          # [m]
      period: 20.0         # one lap [s]
      phase: 0.0           # where the lead-in joins the circle [rad]; 0 = +x side of the centre
      direction: 1         # 1 = counter-clockwise in x-z (x forward, z up), -1 = clockwise
      lead_in: 5.0         # smooth blend from the shovel's position onto the circle [s]
    frame_id: cabin        # frame of reference_point

    # --- topics (or remap them) ---
    topics:
      joint_states: joint_states
      shovel_position: shovel_position
      commands: joint_velocity_commands
      reference: reference
      reference_point: reference_point
      diagnostics: /diagnostics
