# The default run: MAMECS on the 4-agent task (the paper's Table 1), on this machine's CPU.
# Override anything on the command line, e.g. `env=explore16 seed=3 algorithm.lr_actor=3e-4`;
# sweep with `-m seed=0,1,2,3,4,5`.
defaults:
  - train_schema
  - env: explore4
  - algorithm: mamecs
  - critic: attention
  - collector: default
  - logger: csv
  - _self_

seed: 0
device: cpu
total_frames: 2160000
resume: null
threads: 0

hydra:
  run:
    dir: runs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    chdir: false
