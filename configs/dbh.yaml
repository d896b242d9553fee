# DBH estimation (issue 3): every key of the dbh: section with its default.
# Defaults = the paper's best method: A_N + Hyper + C_NLS + V_median, h = 0.60 m, n_cyls = 5, eps = 0.02 m.
# Units: metres, degrees where a key says _deg. Docstrings with limits: dbh/config.py.
# Use: treeslam dbh --map map.ply --config configs/dbh.yaml --out trees.csv
dbh:
  breast_height_m: 1.3
  slice_thickness_m: 0.6
  n_cyls: 5
  q: 20
  ransac_eps_m: 0.02
  ransac_iterations: 100
  axis: A_N
  cylinder: C_NLS
  voting: V_median
  circle: hyper
  normals_weight: 1.0
  nls_iterations: 15
  min_points_per_cylinder: 8
  max_points_per_cylinder: 400
  max_dbh_m: 2.0
  min_cylinder_share: 0.5
  model_error_ratio: 0.3
  out_of_roundness: 0.0175
  surface_noise_m: 0.015
  noise_correction: true
  range_noise_m: null
  noise_min_gap_deg: 60.0
  max_tilt_deg: 35.0
  max_cylinder_spread: 0.25
  continuity_filter: true
  tape_correction: true
  bark_visibility: 0.125
  seed: 0
  ground:
    cell_m: 1.0
    percentile: 2.0
    max_step_m: 0.3
  segment:
    band_min_m: 1.0
    band_max_m: 2.0
    cluster_cell_m: 0.05
    min_radius_m: 0.02
    max_radius_m: 0.5
    min_points: 30
    n_sub_bands: 4
    min_arc_deg: 60.0
    max_residual_ratio: 0.25
    max_points: 150
