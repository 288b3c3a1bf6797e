# metrics.csv as always, plus a wandb run: offline unless the user chose online (`wandb login`).
backend: wandb
wandb_mode: offline
project: mamecs
log_every_batches: 10
