# deepc_controller profile "m545_4dof": the product problem with all four arm joints active.
# Holds only what differs from the recommended m545_2dof profile (the node's defaults).
#
#   deepc_controller --ros-args --params-file config/m545_4dof.yaml -p hankel_file:=hankel.npz
#
# Telescope and shovel move in the null space of the shovel-point cost; they are pulled
# toward their pose at activation (hold.*) with a higher input weight, so they stay where the
# data are. Like the 2-DOF profile it picks the artifact's 150 columns nearest to the current
# trajectory at every rebuild (online.select), so build the artifact from the whole recording
# (build_hankel --window :): with a fixed 150-column artifact the redundant joints left the
# data on larger circles (docs/results/2026-12-22-suite.md).
/**/deepc_controller:
  ros__parameters:
    lambda_g: 0.5
    R: [1.0, 1.0, 100.0, 100.0]
    hold.joints: ["telescope", "shovel"]
