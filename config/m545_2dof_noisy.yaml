# deepc_controller profile "m545_2dof_noisy": the product problem with boom and dipper for
# noisy shovel measurements (the thesis's noise model (5.9) at eta ~ 0.02). Holds only what
# differs from the recommended m545_2dof profile (the node's defaults).
#
#   build_hankel BAG --out hankel.npz --t-ini 20 --n 20 --smooth-outputs 0.7 ...
#   deepc_controller --ros-args --params-file config/m545_2dof_noisy.yaml \
#       -p hankel_file:=hankel.npz
#
# A longer past window averages the noise; a softer fit to the noisy past window (lambda_y)
# and more regularization of g keep the predictor from following the noise.
/**/deepc_controller:
  ros__parameters:
    t_ini: 20
    n: 20
    lambda_g: 10.0
    lambda_y: 300.0
