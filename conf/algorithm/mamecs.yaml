# Multi-agent SAC with the shared attention critic (paper §3.3, §4.3 hyper-parameters).
name: mamecs
lr_actor: 0.001
lr_critic: 0.001
gamma: 0.99
alpha: 0.2
auto_alpha: false
batch_size: 1024
updates_per_batch: 4
buffer_size: 200000
tau: 0.005
max_grad_norm: 10.0
reward_scale: 1.0
warmup_frames: 7200
