"""Transport-free forest SLAM: message decoding, deskewing, ICP front end, GTSAM back end."""

import os

# With slam.num_threads > 1, small_gicp's OpenMP threads sleep while they wait instead of spinning, unless the user
# chose: on a 2-core host shared with other work a spinning thread takes the core its partner needs, and two threads
# then ran at 0.6-0.8x one thread's rate; waiting passively, at 0.8-1.2x (docs/slam-frontend.md, "Two threads").
# libgomp reads this once, when small_gicp is first imported (lazily, after this).
if "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ:
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
