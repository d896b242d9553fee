"""treeslam: factor-graph lidar SLAM for forests with per-tree diameter (DBH) estimation.

The top-level packages are
  * ``sim``     - forest and sensor simulator that writes ROS bags with ground truth,
  * ``dbh``     - diameter-at-breast-height estimation (the paper's methods),
  * ``slam``    - transport-free mapping pipeline (front end and GTSAM back end),
  * ``service`` - the long-running Eclipse Zenoh service and bag replay,
  * ``treeslam``- what they share: errors, config, the CLI.
"""

__version__ = "0.1.0"
