# The multi-head attention critic (paper eqs. for Q_i, x_i, alpha_ij^h), MAAC's stabilisers on.
name: attention
hidden_dim: 128
n_heads: 4
shared_encoders: true
grad_scale_shared: true
attention_logit_reg: 0.001
# auto: bfloat16 mixed precision on a CPU with AMX tiles (Q head and attention in float32),
# float32 elsewhere; or float32 / bfloat16.
precision: auto
