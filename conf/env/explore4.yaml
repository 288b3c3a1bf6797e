# At most 4 agents: the paper's Table 1 and Fig. 4.
preset: explore4
num_envs: 12
overrides: {}
backend: auto  # the step's code: auto (numba on a CPU), torch, numba
