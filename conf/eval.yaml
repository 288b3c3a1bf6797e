# mamecs-eval checkpoint=PATH episodes=1000 output=PATH.json
defaults:
  - eval_schema
  - override hydra/job_logging: disabled  # print the JSON only, leave no log file behind
  - _self_

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
