# The whole pipeline at a glance: etr -> backgrounds -> calibrate -> render -> ik -> shards -> train -> evaluate
# (and check_params beside them: every params.yaml key checked on every `dvc repro`)
# Code deps of a stage: its module, its library folder (datagen/<lib>, model/training, evaluation) and the
# core/ and pipeline/params/ files it imports; tests/pipeline/test_stage_deps.py checks them against the imports.
stages:
  check_params:
    # every key of params.yaml checked after each edit of it, also when no other stage reruns;
    # no stage depends on its output
    cmd: python -m pipeline.check_params --out data/params/checked.json
    deps:
      - params.yaml
      - pipeline/check_params.py
      - pipeline/__init__.py   # pins the float path (core/floatpaths.py)
      - core/floatpaths.py
      - pipeline/params
      - core/blocks.py
      - core/camera.py
      - core/cli.py
      - core/crop.py
      - core/errors.py
      - core/files.py
      - core/log.py
      - core/params.py
      - model/config.py
    outs:
      - data/params/checked.json
  etr:
    cmd: python -m pipeline.etr --out data/etr
    deps:
      - inputs/etr        # a real treebank goes here (etr.source: inputs/etr)
      - pipeline/etr.py
      - pipeline/__init__.py   # pins the float path (core/floatpaths.py)
      - core/floatpaths.py
      - datagen/etr
      - core/blocks.py
      - core/board.py
      - core/cli.py
      - core/errors.py
      - core/files.py
      - core/log.py
      - core/params.py
      - core/rng.py
      - core/tables.py
      - pipeline/params/__init__.py
      - pipeline/params/backgrounds.py
      - pipeline/params/etr.py
    params:
      - seed
      - subset
      - etr
      - backgrounds.ids
      - backgrounds.val
    outs:
      - data/etr
  backgrounds:
    # Real photos: put them in inputs/photos and set backgrounds.source: inputs/photos
    cmd: python -m pipeline.backgrounds --out data/backgrounds
    deps:
      - inputs/photos
      - pipeline/backgrounds.py
      - pipeline/__init__.py   # pins the float path (core/floatpaths.py)
      - core/floatpaths.py
      - datagen/backgrounds
      - core/board.py
      - core/camera.py
      - core/cli.py
      - core/errors.py
      - core/files.py
      - core/log.py
      - core/nico_arm.py
      - core/params.py
      - core/rng.py
      - pipeline/params/__init__.py
      - pipeline/params/backgrounds.py
    params:
      - seed
      - backgrounds.source
      - backgrounds.ids
      - backgrounds.val
      - backgrounds.distractors
      - backgrounds.board.squares
      - backgrounds.board.square_size
      - backgrounds.board.margin
      - backgrounds.board.origin_in_torso
      - backgrounds.camera
      - backgrounds.calibration_views
      - backgrounds.supersample
      - backgrounds.sensor
    outs:
      - data/backgrounds
  calibrate:
    # one instance per photo: intrinsics from the shared views (identical in every instance),
    # undistortion and PnP from its own photo, so a changed photo recalibrates only itself
    foreach: ${backgrounds.ids}
    do:
      cmd: python -m pipeline.calibrate --backgrounds data/backgrounds --out data/calibration ${item}
      deps:
        - pipeline/calibrate.py
        - pipeline/__init__.py   # pins the float path (core/floatpaths.py)
        - core/floatpaths.py
        - datagen/calibration
        - core/board.py
        - core/cli.py
        - core/errors.py
        - core/files.py
        - core/log.py
        - core/params.py
        - pipeline/params/__init__.py
        - pipeline/params/backgrounds.py
        - pipeline/params/calibrate.py
        - data/backgrounds/${item}.png
        - data/backgrounds/views
      params:
        - backgrounds.board.squares
        - backgrounds.board.square_size
        - calibrate
      outs:
        - data/calibration/${item}.json
        - data/calibration/${item}.png
  render:
    # one stage per background: a changed photo or calibration re-renders only its own samples
    foreach: ${backgrounds.ids}
    do:
      cmd: >-
        python -m pipeline.render --etr data/etr --calibration data/calibration --out data/renders
        --background ${item}
      deps:
        - pipeline/render.py
        - pipeline/__init__.py   # pins the float path (core/floatpaths.py)
        - core/floatpaths.py
        - datagen/render
        - core/blocks.py
        - core/board.py
        - core/camera.py
        - core/cli.py
        - core/errors.py
        - core/files.py
        - core/log.py
        - core/noise.py
        - core/params.py
        - core/renders.py
        - core/rng.py
        - core/tables.py
        - pipeline/params/__init__.py
        - pipeline/params/backgrounds.py
        - pipeline/params/render.py
        - data/etr/samples.parquet
        - data/etr/layouts.parquet
        - data/calibration/${item}.json
        - data/calibration/${item}.png
      params:
        - seed
        - backgrounds.board.squares
        - backgrounds.board.square_size
        - backgrounds.board.block_size
        - backgrounds.board.levels
        - render.jpeg_quality
        - render.noise
        - render.light
        - render.background
        - render.material
        - render.shadow
      outs:
        - data/renders/${item}.parquet
  ik:
    cmd: python -m pipeline.ik --etr data/etr --out data/ik --report reports/ik.png
    deps:
      - pipeline/ik.py
      - pipeline/__init__.py   # pins the float path (core/floatpaths.py)
      - core/floatpaths.py
      - datagen/ik
      - core/blocks.py
      - core/board.py
      - core/cli.py
      - core/errors.py
      - core/files.py
      - core/joints.py
      - core/log.py
      - core/nico_arm.py
      - core/noise.py
      - core/params.py
      - core/rng.py
      - core/tables.py
      - pipeline/params/__init__.py
      - pipeline/params/backgrounds.py
      - pipeline/params/ik.py
      - pipeline/params/render.py
      # read only with ik.target: actual (per-sample noisy targets)
      - data/etr/samples.parquet
      - data/etr/layouts.parquet
    params:
      # ik.target: actual also reads render.noise; it is not declared here, so that in the
      # default grid mode a noise change does not rerun ik. actual.parquet records the noise it
      # was solved for and shards refuses labels solved for other noise.
      - seed
      - backgrounds.board
      - ik
    outs:
      - data/ik
    plots:
      - reports/ik.png:   # a plot: DVC keeps a stage with a plain uncached output out of its run cache
          cache: false
  shards:
    cmd: >-
      python -m pipeline.shards --etr data/etr --renders data/renders --ik data/ik --calibration data/calibration
      --out data/shards
    deps:
      - pipeline/shards.py
      - pipeline/__init__.py   # pins the float path (core/floatpaths.py)
      - core/floatpaths.py
      - datagen/shards
      - core/blocks.py
      - core/board.py
      - core/camera.py
      - core/cli.py
      - core/errors.py
      - core/files.py
      - core/joints.py
      - core/log.py
      - core/nico_arm.py
      - core/noise.py
      - core/params.py
      - core/renders.py
      - core/rng.py
      - core/shards.py
      - core/tables.py
      - pipeline/params/__init__.py
      - pipeline/params/backgrounds.py
      - pipeline/params/ik.py
      - pipeline/params/render.py
      - pipeline/params/shards.py
      - data/etr/samples.parquet
      - data/etr/layouts.parquet
      - data/renders
      - data/ik
      - data/calibration        # the cameras, into the shard metadata
    params:
      - seed
      - subset
      - backgrounds.ids
      - ik.target
      - render.noise      # checked against the noise of per-sample labels (ik.target: actual)
      - shards
    outs:
      - data/shards
  train:
    # torchrun --nproc_per_node N -m pipeline.train for DDP; the resume state persists across runs
    cmd: >-
      python -m pipeline.train --shards data/shards --ik-grid data/ik/grid.parquet --models models
      --state data/train --live metrics/train
    deps:
      - pipeline/train.py
      - pipeline/__init__.py   # pins the float path (core/floatpaths.py)
      - core/floatpaths.py
      - model/batch.py
      - model/checkpoint.py
      - model/config.py
      - model/data.py
      - model/detector.py
      - model/grounding.py
      - model/language.py
      - model/network.py
      - model/pooling.py
      - model/training
      - model/transform.py
      - model/visuomotor.py
      - model/vocab.py
      - datagen/shards/inputs.py   # the IK table's one reader (the cell head's outputs)
      - core/blocks.py
      - core/board.py
      - core/camera.py
      - core/cli.py
      - core/crop.py
      - core/errors.py
      - core/files.py
      - core/joints.py
      - core/log.py
      - core/nico_arm.py
      - core/noise.py
      - core/params.py
      - core/rng.py
      - core/shards.py
      - core/tables.py
      - pipeline/params/__init__.py
      - pipeline/params/backgrounds.py
      - pipeline/params/train.py
      - data/shards
      - data/ik/grid.parquet   # the IK table: the cell head outputs its joints (visuomotor.reach: cell)
    params:
      - train
      - backgrounds.board.squares       # the board crop and the cell head's grid
      - backgrounds.board.square_size   # the grounded head's camera rays
      - backgrounds.board.block_size
      - backgrounds.board.levels
    outs:
      - models
      - data/train:          # resume state (model + optimiser + data position), kept across runs
          persist: true
          cache: false
    metrics:
      - metrics/train/metrics.json:
          cache: false
          persist: true
    plots:
      - metrics/train/plots/metrics:
          x: step
          cache: false
          persist: true
  evaluate:
    cmd: >-
      python -m pipeline.evaluate --shards data/shards --models models --etr data/etr --ik data/ik
      --calibration data/calibration --reports reports
    deps:
      - pipeline/evaluate.py
      - pipeline/__init__.py   # pins the float path (core/floatpaths.py)
      - core/floatpaths.py
      - datagen/ik
      - evaluation
      - model/batch.py
      - model/checkpoint.py
      - model/config.py
      - model/data.py
      - model/detector.py
      - model/grounding.py
      - model/language.py
      - model/metrics.py
      - model/network.py
      - model/pooling.py
      - model/predict.py
      - model/transform.py
      - model/visuomotor.py
      - model/vocab.py
      - core/blocks.py
      - core/board.py
      - core/camera.py
      - core/cli.py
      - core/crop.py
      - core/errors.py
      - core/files.py
      - core/joints.py
      - core/log.py
      - core/nico_arm.py
      - core/noise.py
      - core/params.py
      - core/rng.py
      - core/shards.py
      - core/tables.py
      - pipeline/params/__init__.py
      - pipeline/params/backgrounds.py
      - pipeline/params/evaluate.py
      - pipeline/params/ik.py
      - models
      - data/shards          # val: the evaluation; train: mean joints (constant control), block distribution
      - data/etr/layouts.parquet
      - data/calibration     # projects the predicted grasp point onto the report's example images
      - data/ik              # read with ik.target: actual (the noisy target centres)
    params:
      - seed
      - backgrounds.board
      - ik.target
      - evaluate
    metrics:
      - reports/metrics.json:
          cache: false
          persist: true   # written atomically by the stage: an interrupted run keeps the committed ones
    plots:
      - reports/evaluate/per_class.csv:
          cache: false
          persist: true
          template: bar_horizontal
          x: ap
          y: class
      - reports/evaluate/mse_by_blocks.csv:
          cache: false
          persist: true
          x: n_blocks
          y: mse
      - reports/evaluate/reach_by_same_class.csv:
          cache: false
          persist: true
          x: same_class_blocks
          y: success_rate
      - reports/evaluate/figures:
          cache: false
          persist: true
    outs:
      - reports/index.html:
          cache: false
          persist: true
      - reports/evaluate/per_cell.csv:
          cache: false
          persist: true
      - reports/evaluate/per_joint.csv:
          cache: false
          persist: true
      - reports/evaluate/predictions.csv:
          cache: false
          persist: true
      - reports/evaluate/per_background.csv:
          cache: false
          persist: true
