# The SLAM front end's settings (section `slam:`), every key at its default.
# Units: metres, seconds, degrees where the name says _deg. See slam/config.py for each key's meaning.
# The back end's keys (slam.graph) are in slam/graph/config.py.
# (slam.mode, icp or graph, is left to its default: the graph engineer's switch.)
slam:
  # Move every point of a sweep to the scan's stamp using the motion prior (False reproduces the paper).
  deskew: true
  # Points closer to the lidar than this are dropped (the vehicle and mast), metres.
  min_range: 1.0
  # Points farther than this are dropped, metres.
  max_range: 60.0
  # Voxel size the scan is thinned to before registration, metres (0.3-0.5 keeps 20 Hz on 2 cores).
  registration_voxel: 0.4
  # Voxel of the output map: one point per 2 cm voxel is the paper's one point per 8 cm^3, metres.
  map_voxel: 0.02
  # Voxel of the local map that scans are registered against (one point per voxel), metres.
  local_map_voxel: 0.3
  # Local-map points farther than this from the vehicle (horizontally) are dropped, metres.
  local_map_radius: 40.0
  # The registration target (points, covariances, KdTree) is rebuilt every this many registered scans.
  local_map_rebuild_scans: 10
  # ICP correspondences farther apart than this are rejected, metres.
  max_correspondence_distance: 1.0
  # Maximum ICP (GICP) iterations per scan.
  max_iterations: 30
  # Registration with fewer inliers (fraction of the downsampled scan) falls back to odometry.
  min_inlier_fraction: 0.3
  # Scans with fewer valid points than this (after range filtering) are skipped.
  min_points: 200
  # Largest allowed disagreement between ICP and the odometry prediction per scan, metres.
  max_jump_translation: 0.5
  # Largest allowed rotational disagreement between ICP and the odometry prediction, degrees.
  max_jump_rotation_deg: 5.0
  # Registration whose Hessian is worse conditioned than this (degenerate geometry) falls back to odometry.
  max_condition_number: 100000.0
  # Threads small_gicp may use for covariances and registration (the results do not depend on it; 2 gained up to 60 %
  # over 1 on short runs on a 2-core host, nothing over 5 minutes, and took a fifth more CPU: docs/slam-frontend.md, "Two threads").
  num_threads: 1
  # Insert every n-th registered scan into the output map (the local map gets every scan).
  map_update_every: 1
  # Only points within this range of the lidar go into the output map (DBH needs near stems), metres.
  map_max_range: 30.0
