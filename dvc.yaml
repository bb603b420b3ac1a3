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
