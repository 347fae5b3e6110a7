# DySEL (Chang, Osa & Harada 2026): both ends learned under a width penalty and the coverage
# constraint mean(1 - Z) <= epsilon, the multiplier by dual ascent (see DySELSupport). The paper
# uses 128 bins (network.num_bins=128); the recipes keep their own bin count for comparability.
name: dysel
support:
  _target_: torchrl_ahl.DySELSupport
  v_min: -1.0
  v_max: 1.0
  num_bins: ${network.num_bins}
  sigma_ratio: 0.75
  alpha: 0.01
  epsilon: 0.005
  lr: 0.001
  dual_lr: 0.001
  initial_lambda: 0.0
  grad_sigmas: 1.0
  encoding: hl_gauss
  symlog: false
