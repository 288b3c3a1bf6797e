# Arrivals up to 16 agents: the paper's Fig. 5.
preset: explore16
num_envs: 12
overrides: {}
backend: auto  # the step's code: auto (numba on a CPU), torch, numba
