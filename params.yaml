# The paper's configuration: the full set (625 layouts x 15 backgrounds x 4 variants).
# Quick runs override keys with `dvc exp run -S key=value` (see README).
seed: 2020
subset: 0              # keep the first N samples of the canonical order; 0 = all 37,500

etr:
  source: synthetic    # or a path to an ETR treebank: a folder or a .zip with layouts.xml ...
  discard_commented: true
  generator:           # the built-in ETR-format generator (used when source is synthetic)
    layouts: 625
    chain_length: 5    # layouts per chain; neighbours differ by one moved block (2 scenes per link)
    blocks_per_layout: {min: 2, max: 12, mean: 4.5}
    max_height: 8
    stack_probability: 0.45    # a new block goes onto an existing stack (else onto a free cell)
    stack_height_decay: 0.7    # which stack: weight decay ** height (few high stacks)
    commands_per_scene: [3, 5]
    commented_fraction: 0.03   # commands annotated as faulty in comments.xml
    fully_commented_scenes: 8  # scenes whose every command is annotated (exercises the scene discard)
    density: {centre: 4.0, corners: 4.0, width: 1.3}  # cell weights 1 + centre bump + corner bumps (paper: ~5x densest/sparsest)
    # Instances per class in the paper's validation set (its class table): the class mix to match.
    class_weights:
      cube_magenta: 297
      cube_green: 5355
      cube_white: 2001
      cube_red: 6132
      cube_yellow: 4128
      cube_gray: 5718
      cube_cyan: 1125
      cube_blue: 3783
      prism_magenta: 255
      prism_green: 342
      prism_white: 69
      prism_red: 534
      prism_yellow: 342
      prism_gray: 423
      prism_cyan: 381
      prism_blue: 276

backgrounds:
  source: synthetic    # or a folder of photos named <id>.png / <id>.jpg
  ids: [bg00, bg01, bg02, bg03, bg04, bg05, bg06, bg07, bg08, bg09, bg10, bg11, bg12, bg13, bg14]
  val: [bg12, bg13, bg14]            # the paper's 3 validation backgrounds, near the robot's view
  distractors: [bg03, bg07, bg10, bg13]  # 3 of the 12 training and 1 of the 3 validation ones
  board:               # the one board geometry: used by backgrounds, calibrate, render, ik
    squares: 8
    square_size: 0.03
    margin: 0.02
    block_size: 0.026
    levels: 8
    origin_in_torso: [0.40, -0.04, 0.52]   # board origin (far right corner) in NICO's torso frame
  # --- synthetic photos only (source: synthetic); the ground truth goes to data/backgrounds/truth
  camera:              # the one simulated lab camera of all 15 photos and the calibration views
    size: [1920, 1080]
    fx: 1385.0
    fy: 1382.5
    cx: 964.3
    cy: 536.8
    dist: [-0.115, 0.092, 0.0007, -0.0005, -0.028]   # OpenCV k1 k2 p1 p2 k3
  calibration_views: 12   # dedicated checkerboard shots (data/backgrounds/views) for calibrateCamera
  supersample: 1          # pinhole render scale before the distortion warp (pyrender adds 4x MSAA)
  sensor: {blur_px: 0.7, shot_noise: 0.0006, read_noise: 0.004, vignetting: 0.18}

shards:
  rows_per_file: 1000      # samples per data/shards/<split>/part-NNNNN.parquet
  row_group_size: 64       # rows per Parquet row group: the loader's unit of reading (~5 MB)
  shuffle: true            # on-disk order: a seeded permutation of each split (false: canonical order)
  min_target_visible: 0.0  # a target flagged hidden, or visible below this fraction, excludes its sample
  compression: zstd        # Parquet codec of the columns other than the JPEG bytes (stored as they are)
