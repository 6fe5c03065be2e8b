"""rosbag2 bags with rosbags, by job (no ROS needed):

- `deepc_ros.bagio.record`: `BagRecorder`, crash-safe recording (the data_collector node);
- `deepc_ros.bagio.repair`: `recover_bag`, `needs_recovery`: bags a killed recording left;
- `deepc_ros.bagio.read`: `read_series`, `read_bags`, `bag_infos`, `expand_bags`: bags into
  `deepc_ros.core.resample.Series` per role;
- ``python -m deepc_ros.bagio {recover,info} BAG ...`` on the command line.

The public names of the three are importable from here too. Every error is a `BagError` (a
ValueError) with one line naming the bag and the problem.
"""

from deepc_ros.bagio.common import LOCK_NAME, BagError, typestore
from deepc_ros.bagio.read import BagInfo, bag_infos, expand_bags, read_bags, read_series
from deepc_ros.bagio.record import RECORD_TOPICS, STORAGES, BagRecorder, free_output_path
from deepc_ros.bagio.repair import needs_recovery, recover_bag
from deepc_ros.core.resample import Series

__all__ = [
    "LOCK_NAME",
    "RECORD_TOPICS",
    "STORAGES",
    "BagError",
    "BagInfo",
    "BagRecorder",
    "Series",
    "bag_infos",
    "expand_bags",
    "free_output_path",
    "needs_recovery",
    "read_bags",
    "read_series",
    "recover_bag",
    "typestore",
]
