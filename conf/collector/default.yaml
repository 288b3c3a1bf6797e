# One 60-step episode of every environment per batch (frames = env steps x num_envs).
frames_per_batch: 720
