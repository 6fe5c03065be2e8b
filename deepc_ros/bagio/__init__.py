"""rosbag2 bags with rosbags, by job (no ROS needed):

- `deepc_ros.bagio.record`: `BagRecorder`, crash-safe recording (the data_collector node);
- `deepc_ros.bagio.repair`: `recover_bag`, `needs_recovery`: bags a killed recording left;
- `deepc_ros.bagio.read`: `read_series`, `bag_infos`, `expand_bags`: bags into
  `deepc_ros.core.resample.Series` per role;
- ``python -m deepc_ros.bagio {recover,info} BAG ...`` on the command line.

Every error is a `BagError` (a ValueError) with one line naming the bag and the problem.
"""

from deepc_ros.bagio.common import BagError

__all__ = ["BagError"]
