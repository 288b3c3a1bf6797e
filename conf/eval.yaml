# mamecs-eval checkpoint=PATH episodes=1000 output=PATH.json
defaults:
  - eval_schema
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
