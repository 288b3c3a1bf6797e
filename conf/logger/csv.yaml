backend: csv
wandb_mode: offline
project: mamecs
log_every_batches: 10
