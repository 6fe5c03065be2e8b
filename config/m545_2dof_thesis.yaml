# deepc_controller profile "m545_2dof_thesis": the thesis's regularized problem (6.3) with
# boom and dipper: l1 penalties on g and sigma, inf-norm slew-rate and acceleration terms.
# Holds only what differs from the recommended m545_2dof profile (the node's defaults); like
# it, it solves on the artifact columns nearest to the current trajectory (online.select) plus
# the latest closed-loop columns. (6.3) has no exact solver fast enough for 20 Hz (the exact
# dense back-end takes 40-300 ms here): OSQP at eps 1e-4 with a fixed work budget of 600
# iterations (about 40 ms on a 2-core machine, docs/results).
#
#   deepc_controller --ros-args --params-file config/m545_2dof_thesis.yaml \
#       -p hankel_file:=hankel.npz
/**/deepc_controller:
  ros__parameters:
    problem: "thesis"
    lambda_g: 1.0
    lambda_y: 100000.0
    lambda_u: 10.0
    lambda_a: 1.0
    solver: "osqp"
    eps_abs: 0.0001
    eps_rel: 0.0001
    refine_eps: 0.0
    max_iter: 600
