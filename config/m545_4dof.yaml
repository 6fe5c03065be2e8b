# deepc_controller for the M545 with all four arm joints active (4-DOF).
# Use: deepc_controller --ros-args --params-file config/m545_4dof.yaml -p hankel_file:=FILE.npz
# Doubles keep a decimal point (rclpy refuses 1 for a double parameter); .inf is infinity.
# t_ini, n, dt, joints (= artifact inputs) and outputs must match the Hankel artifact, or
# configure fails naming the field. The weights are the thesis's M545 setting (issue 3 sizes:
# T_ini = N = 25, Q = 1000 I, lambda_g = 100, lambda_y = 1e5, lambda_u = lambda_a = 10,
# |u| <= 0.5); a starting point for deepc_tune, not a closed-loop-verified tuning. Not the
# thesis's: R 100 on telescope and shovel with the hold below (the pipeline's measured 4-DOF
# setting; without it the redundant joints drift out of the data's range, README).
deepc_controller:
  ros__parameters:
    autostart: false
    hankel_file: ""
    # Active joints = DeePC inputs, in command order.
    joints: [boom, dipper, telescope, shovel]
    # Shovel point only; add joint names (e.g. telescope) to weight them through Q.
    outputs: [x, z]
    command_format: joint_state   # or float64_multi_array (values in `joints` order)
    pairing: same                 # build_hankel's row convention (y_k before u_k acts)

    # --- DeePC (thesis eq. 6.3) ---
    t_ini: 25
    n: 25
    dt: 0.05
    Q: [1000.0]
    R: [1.0, 1.0, 100.0, 100.0]
    lambda_g: 100.0
    lambda_y: 100000.0
    sigma_norm: l1     # l1 = thesis (6.3); l2 = lambda_y ||sigma||^2, a changed
                       # problem for noisy outputs (eta 0.02: lambda_y 3e3, README)
    g_norm: l1         # l1 = thesis (6.3); l2 = lambda_g ||g||^2 (quadratic regularization,
                       # a changed problem; README, noise results)
    rate_norm: inf     # inf = thesis (6.3); l2 = lambda_u ||du_k||^2, lambda_a ||a_k||^2 (a
                       # changed problem). With sigma_norm, g_norm and rate_norm all l2 and
                       # solver dense every solve is exact in ~1 ms (README, quadratic problem;
                       # deepc_demo --problem quadratic uses lambda_g 3 (2-DOF) / 0.5
                       # (4-DOF), lambda_y 1e8, lambda_u 100, lambda_a 1)
    lambda_u: 10.0
    lambda_a: 10.0
    # boom, dipper [rad/s], telescope [m/s], shovel [rad/s]
    u_min: [-0.5, -0.5, -0.4, -0.8]
    u_max: [0.5, 0.5, 0.4, 0.8]
    time_limit: 0.04   # solver budget per tick [s]; 0.0 = no deadline

    # --- hold of the redundant joints (input cost ||u - u_ref||_R^2, u_ref toward the pose) ---
    hold:
      joints: [telescope, shovel]   # remove the block for the thesis's ||u||_R^2
      gain: 0.3        # [1/s] u_ref = clip(gain * (pose - q), -max_rate, max_rate)
      max_rate: 0.1    # [rad/s, m/s]
      # position: [0.8, 0.0]   # hold pose [m, rad]; unset = the pose at activation

    # --- online data update (core/online.py; README, the controller) ---
    online:
      window: 0          # samples of the latest closed loop whose Hankel columns join the
                         # artifact's (>= t_ini + n; 0 = off). deepc_demo --problem quadratic:
                         # t_ini + n + 15 (45 at t_ini 10, n 20), with the all-quadratic
                         # problem (a rebuild takes ~5 ms there)
      every: 5           # rebuild the problem every this many ticks

    # --- safety ---
    stale_timeout: 0.1
    max_fallback_ticks: 5
    max_tracking_error: 1.0  # [m] stops the loop (zero, ERROR) until re-activated; 0.0 = off

    # --- reference ---
    reference:
      type: circle
      center: [5.5, 0.5]
      radius: 0.5
      period: 20.0
      phase: 0.0
      direction: 1
      lead_in: 5.0
    frame_id: cabin
