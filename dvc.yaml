# The whole pipeline at a glance: etr -> backgrounds -> calibrate -> render -> ik -> shards -> train -> evaluate
stages:
  etr:
    cmd: python -m pipeline.etr
    deps:
      - pipeline/etr.py
      - pipeline/etr_format.py
      - pipeline/etr_generator.py
      - pipeline/samples.py
      - pipeline/blocks.py
      - pipeline/common.py
    params:
      - seed
      - subset
      - etr
      - backgrounds.ids
      - backgrounds.val
    outs:
      - data/etr
  ik:
    cmd: python -m pipeline.ik
    deps:
      - pipeline/ik.py
      - pipeline/robot.py
      - pipeline/nico_arm.py
      - pipeline/board.py
      - pipeline/noise.py
      - pipeline/common.py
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
      - reports/ik.png:
          cache: false
