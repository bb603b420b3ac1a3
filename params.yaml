# The paper's configuration: the full set (625 layouts x 15 backgrounds x 4 variants).
# Quick runs override keys with `dvc exp run -S key=value` (see README).
seed: 2020
subset: 0              # keep the first N samples of the canonical order; 0 = all 37,500

etr:
  source: synthetic    # or a path to an ETR treebank: a folder or a .zip with layouts.xml ...
  discard_commented: true
  max_words: 64        # a longer command is discarded (discarded.csv); keep <= train.language.max_tokens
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
    dead_end_scenes: 25        # scenes from a chain layout to a layout that starts no scene (a real treebank's structure)
    unused_layouts: 10         # layouts in no scene (discarded by the reader, as a real treebank's would be)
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
    origin_in_torso: [0.33, -0.05, 0.37]   # board origin (far right corner) in NICO's torso frame (ik: levels 0-6 all reachable)
  # --- synthetic photos only (source: synthetic); the ground truth goes to data/backgrounds/truth
  camera:              # the one simulated lab camera of all 15 photos and the calibration views
    size: [1920, 1080]
    fx: 1385.0
    fy: 1382.5
    cx: 964.3
    cy: 536.8
    dist: [-0.115, 0.092, 0.0007, -0.0005, -0.028]   # OpenCV k1 k2 p1 p2 k3
  calibration_views: 10   # dedicated checkerboard shots (data/backgrounds/views) for calibrateCamera
  supersample: 1          # pinhole render scale before the distortion warp (pyrender adds 4x MSAA)
  sensor: {blur_px: 0.7, shot_noise: 0.0006, read_noise: 0.004, vignetting: 0.18}

calibrate:
  intrinsics: views      # views: calibrateCamera over data/backgrounds/views; known: use `known`
  known: null            # {K: [[fx,0,cx],[0,fy,cy],[0,0,1]], dist: [k1,k2,p1,p2,k3]} for intrinsics: known
  min_views: 3           # fewer views with a detectable board is an error
  pnp: {reproj_threshold_px: 2.0, confidence: 0.999, iterations: 500}
  max_rmse_px: 1.0       # a photo whose board reprojects worse stops the stage

render:
  workers: 0             # render processes, each with its own EGL context; 0 = all cores
  jpeg_quality: 90       # of the 990 x 540 JPEG bytes in data/renders/<id>.parquet (~95 KB each)
  noise:                 # the paper's per-block pose noise of variants 1-3 (core.noise; ik reads it too)
    scale: 0.10          # +- fraction per dimension
    rot_xy_deg: 6.0      # +- about the block's x and y axes, through its centroid
    rot_z_deg: 10.0      # +- about z
    displacement: 0.01   # +- metres along each board axis
  light:                 # the virtual directional light, drawn per sample (clean ones too)
    elevation_deg: [35, 80]   # above the board plane
    azimuth_deg: [0, 360]     # about the board's z axis
    intensity: [1.6, 3.2]     # times the photo's exposure factor (from its white squares)
    ambient: [0.25, 0.45]     # likewise
    tint: 0.08                # +- per-channel colour factor
  background:            # the photo's contrast (about its mean) and lightness, per sample
    contrast: [0.8, 1.2]
    lightness: [-20, 20] # 8-bit levels
  material:
    roughness: 0.65      # pyrender metallic-roughness material, non-metal
    grain: 0.10          # std of the grainy texture on every block (fraction of full brightness)
  shadow:                # the blocks' cast shadow on the photo (directional light onto the board plane)
    strength: [0.25, 0.45]
    blur_px: 2.5

ik:
  target: grid           # grid: label a sample with its target's cell (the paper); actual: solve per sample for its noisy block pose
  rest: [0, 0, 0, 0, 0, 0]               # arm hanging down: the start of step A (rad, nico_arm.JOINT_NAMES order)
  prepare_in_board: [0.14, 0.12, 0.20]   # step A: grasp point lifted 20 cm above the board's middle (board frame, m)
  hover: {B: 0.08, C: 0.03}              # steps B and C: grasp point this high above the target (m); D: on it
  reach_tol: 0.001                       # reachable = final (step D) grasp-site error <= this (m)
  workers: 2                             # processes for `actual` (per-sample) solves; grid runs in one
  solver:                # datagen.ik.IKSettings: mink + DAQP, position exact, orientation soft
    orientation_cost: 0.05               # grasp from above: fingers along `approach` (a soft task)
    approach: [0, 0, -1]                 # finger axis target in the torso frame: straight down
    posture_cost: 0.05                   # soft pull to `posture` (step A) or to the previous step's angles (B-D)
    posture: [0.0, -1.2, 0.2, -1.3, 0.0, -0.45]  # arm forward, elbow bent, hand down over the board
    max_iters: 60                        # phase 1 (position + orientation + posture)
    polish_iters: 30                     # phase 2 (position only)
    step_tol: 1.0e-5                     # phase 1 stops below this joint step (rad)
    position_tol: 2.0e-5                 # phase 2 stops below this position error (m)
    damping: 1.0e-3                      # Levenberg-Marquardt damping of each QP step

shards:
  rows_per_file: 1000      # samples per data/shards/<split>/part-NNNNN.parquet
  row_group_size: 64       # rows per Parquet row group: the loader's unit of reading (~5 MB)
  shuffle: true            # on-disk order: a seeded permutation of each split (false: canonical order)
  min_target_visible: 0.0  # a target flagged hidden, or visible below this fraction, excludes its sample
  compression: zstd        # Parquet codec of the columns other than the JPEG bytes (stored as they are)

train:                   # the CPU profile: learns from random weights in ~1 h on 2 cores (README; the paper's: `python -m tools.experiments queue paper`)
  backbone: resnet10     # resnet10 (torchvision's ResNet, 1 block per stage)|18|34|50|101|152, mobilenet_v2, mobilenet_v3_large|small, densenet121 (paper: resnet152)
  pretrained: null       # path to a torchvision state dict of the backbone (e.g. ImageNet); null = random init
  norm: group            # group: GroupNorm in backbone, FPN and heads (from scratch, any batch); auto: BN, frozen with pretrained weights; batch|frozen
  stem: resnet           # resnet: torchvision's 7 x 7 stride-2 convolution + 3 x 3 max-pool (paper); patch: one 4 x 4 stride-4 convolution (ResNets, random init)
  width: 32              # a ResNet's channels of the stem and layer1, doubled at each later stage (torchvision's and the paper's: 64; another width trains from random weights): 32 steps 1.9 x faster than 64
  trainable_layers: 5    # ResNet stages that train (5 = all)
  fpn_channels: 64       # FPN and head width (paper: 256)
  pyramid_levels: 3      # 3: P3-P5 (blocks are 8-17 px in the crop); 5: P3-P7 (paper)
  head_depth: 2          # conv layers of the classification and regression heads (paper: 4)
  head_tower: separate   # separate: torchvision's conv tower per detection head (paper); shared: one tower for both (SharedTowerHead)
  focal_loss: batched    # batched: the classification loss for the whole batch at once, softplus by log (model.detector; CPU log1p is scalar); torchvision: its per-image loss (paper)
  frame: board           # board: each image's board crop (core.crop: the board + a full stack, from its calibration); image: the whole image (paper)
  crop_margin: 0.015     # metres around the board's squares inside the crop (a noisy edge block sticks out ~1 cm)
  crop_outline: false    # (frame board) the crop's pixels outside the region's projected outline (convex hull of the board + margin up to a full stack) grey: no block is there, and off-board distractors do not reach the detector
  crop_jitter: {scale: 0.0, shift: 0.075}  # (frame board) each training crop's box scaled by up to 1 +- scale and shifted by up to shift of its size (core.crop.jittered_crop): new intrinsics for the camera input, every block kept inside; 0, 0 = off
  input_size: [320, 192] # [width, height] the model sees: the crop's size (paper: the whole image at [990, 540])
  size_divisible: 32     # the batched image is padded to a multiple of this (torchvision's default)
  iterations: 6600       # ~61 min on an AVX2-only EPYC in fp32 (14.5-15.6 images/s); 52,800 images = 1.76 epochs (paper: 32000)
  batch_size: 8          # per process (paper: 1)
  precision: auto       # training steps' convolutions (backbone, FPN, detection heads): bf16 autocast or fp32; auto = bf16 where the CPU has AVX512_BF16/AMX or the GPU bf16, else fp32 (emulated bf16 is ~11 x slower); evaluation runs fp32
  precision_scope: grounding  # grounding: the grounded head's conv tower autocasts too (where fusion is grounded); detector: backbone, FPN and detection heads only (cpu-profile-v11 and before)
  samples: 0             # train on the first N training rows only (0 = all; the fitting probe uses 500)
  seed: 0                # initial weights and data order; the paper's three repetitions are seeds 0, 1, 2
  loss: {reg: 1.0, cls: 1.0, vis: 1.0, ground: 1.0}   # l1 SL1 + l2 FL + l3 MSE (+ grounding, fusion grounded); 0 turns a task off
  smooth_l1_beta: 0.1111 # keras-retinanet's sigma 3 (torchvision's smooth L1 uses 1.0)
  optimizer: {name: adamw, lr: 2.0e-4, betas: [0.9, 0.999], eps: 1.0e-8, weight_decay: 1.0e-4}   # paper: adam, 1e-5, eps 1e-9, no decay
  warmup: 200            # iterations of linear lr warm-up (paper: 0)
  schedule: cosine       # cosine: decay to 0 at `iterations`; plateau: the paper's reduce-on-plateau below
  grad_clip: 5.0         # global gradient-norm clip; 0 = off (paper: off)
  plateau_every: 200     # check the mean primary MSE (total loss when vis is off) every this many iterations
  plateau_patience: 2    # (schedule plateau) reduce the lr after this many checks without improvement
  plateau_factor: 0.1
  checkpoint_every: 200  # resume state (data/train/state.pt) every this many iterations
  log_every: 20          # dvclive points: mean of each loss over this many iterations
  workers: 1             # DataLoader processes per training process
  worker_start: spawn    # spawn|forkserver|fork: forked workers can deadlock on thread pools the parent started
  refit:                 # (reach cell) after the last step, the cell MLP alone on the training rows' true boxes (model/training/refit.py; ~30 s)
    steps: 2000          # batches; 0 = no refit
    batch: 64
    lr: 1.0e-3
    support: true        # then no probability for the cells no training target stands in
  anchors:               # one size per pyramid level from P3 (paper: the original implementation's [30, 53, 90, 100, 150] on P3-P7)
    sizes: [10, 20, 40]      # pixels of the crop: a block is 8-17 px wide there
    ratios: [0.7, 1.0, 1.4]  # a block's box is about square (paper: [0.5, 1.0, 1.5])
    scales: [1.0, 1.41]      # (paper: [1.0, 1.26, 1.587])
    scale_with_input: false  # true: sizes are pixels of a 990-wide image, scaled with input_size
  language:              # Transformer encoder over the word ids
    max_tokens: 64       # the semantic nodes' width; a longer training sentence is an error
    d_model: 128
    heads: 4
    layers: 2
    ff_dim: 256
    dropout: 0.1
    padding: longest     # longest: each batch's sentences padded to its longest (fusion grounded only: it pools the tokens); fixed: to max_tokens (paper, pooled)
  visuomotor:
    fusion: grounded     # grounded: sentence attention over the anchors + camera rays (model/grounding.py); paper: every anchor's nodes; pooled: pyramid pooled
    reach: cell          # (grounded) cell: score the target's grid cell, output its IK joints (model/grounding.py); regress: an MLP regresses the joints
    teacher_forcing: 0.5 # (grounded) share of training samples whose joints MLP gets the true target box instead of the attended one
    feature_dim: 0       # (grounded) attended visual features beside the box geometry; 0 = geometry alone
    replay: 4096         # (grounded) the joints MLP also fits the true boxes of the last N training samples seen ...
    replay_batch: 256    # ... this many per step (0 replay = off)
    class_prior: true    # (grounded) the attention adds the detector's scores for the class the sentence names (off where loss.cls is 0)
    level_features: true  # (reach cell) per-level logits from the attended image features: how high the target stands (the box alone cannot tell a block on a block from one a cell further back)
    block_levels: true   # (level_features) the level head also learns the level of every block the detector's anchors match (shards' cells), not only the target's
    sentence_levels: true   # (reach cell) per-level logits from the sentence too: what it says of the target's level ("on top of the brick", "on the table")
    sentence_levels_alone: false  # (sentence_levels) those logits also learn the target's level on their own (their cross-entropy beside the cells')
    decode: mode         # (grounded) at inference: mode = the top anchor's box and the top cell's IK joints; mean = the attention-weighted box and expected joints
    on_board: true       # (grounded) at inference the attention picks among the anchors whose box centre's ray meets some block level's plane over the board's squares: a distractor beside the board is no candidate
    camera: true         # the image's calibrated camera as an input of the joints (a robot knows where its head looks)
    visual_nodes: 4      # (paper/pooled) per anchor, like box regression
    semantic_nodes: 4    # (paper/pooled) per token
    hidden: [256, 256]   # dense layers before the 6 sigmoid joints (paper: [900, 900] sigmoid; grounded: ReLU)
    pooled_size: [9, 16] # [height, width] each FPN level is pooled to, for fusion: pooled

evaluate:                # the validation set through the trained model -> reports/ (metrics.json, index.html)
  batch_size: 4          # validation images per forward pass
  workers: 0             # DataLoader processes
  device: auto           # auto: cuda when available, else cpu; or cpu / cuda:N
  iou_threshold: 0.5     # PASCAL VOC: a detection is a hit at IoU >= this with a same-class box
  score_threshold: 0.05  # detections below this score are left out of the mAP (keras-retinanet's evaluation)
  max_detections: 100    # per image, the highest-scoring ones (keras-retinanet's evaluation)
  reach_radius: 0.5      # simulated reach succeeds within this many block edges of the target's centre
  examples: 8            # validation images drawn in the report (seeded choice)
  example_score: 0.3     # detections drawn on them from this score up
  max_samples: 1500      # the first N validation samples (the shards' seeded order, ~N/3 per background); 0 = all 7,500
  train_samples: 500     # the first N training samples beside them (fitting vs generalising); 0 = none
