# Parameters of the `data_collector` node (defaults; ros2 run deepc_ros data_collector
# --ros-args --params-file config/data_collector.yaml -p output:=my_bag; under a namespace
# too: -r __ns:=/m545, relative topics then resolve in it). Keys /**/data_collector (any
# namespace), strings quoted, doubles with a decimal point. `data_collector --help` lists all.
# Bag time is the node's ROS time when a message arrives: run with use_sim_time:=true in
# simulation. After kill -9 at most `flush_period` is lost; `python -m deepc_ros.bagio recover
# BAG` (or any reader in deepc_ros, e.g. build_hankel) repairs such a bag.
/**/data_collector:
  ros__parameters:
    output: ""                # bag directory to create; "" = rosbag2_YYYY_MM_DD-HH_MM_SS here
    storage: "mcap"           # mcap (zstd chunks, crash-safe) or sqlite3 (commits every flush)
    topics:                   # missing topics are simply not recorded
      - "joint_states"
      - "shovel_position"
      - "imu"
      - "joint_velocity_commands"
      - "reference_point"
      - "/diagnostics"
    compress: true            # zstd chunk compression (mcap only)
    split_duration: 0.0       # bag seconds per part OUT/OUT_0000, ...; 0 = one bag (its
                              # index grows 1.8 MB/h in memory until closed; split long runs)
    flush_period: 0.5         # s between flushes: the most a kill -9 loses
    fsync: true               # fsync at every flush (also survives a power cut)
    append_suffix: false      # true: an existing output becomes output_1, output_2, ...
    record_on_start: true     # false: wait for `ros2 service call ~/record std_srvs/srv/SetBool "{data: true}"`
    discovery_period: 0.5     # s between looks for new publishers of the listed topics
