# deepc_controller profile "m545_4dof": the product problem with all four arm joints active.
# Holds only what differs from the recommended m545_2dof profile (the node's defaults).
#
#   deepc_controller --ros-args --params-file config/m545_4dof.yaml -p hankel_file:=hankel.npz
#
# Telescope and shovel move in the null space of the shovel-point cost; they are pulled
# toward their pose at activation (hold.*) with a higher input weight, so they stay where the
# data are.
/**/deepc_controller:
  ros__parameters:
    lambda_g: 0.5
    R: [1.0, 1.0, 100.0, 100.0]
    hold.joints: ["telescope", "shovel"]
    online.select: 0
