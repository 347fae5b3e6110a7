# Method 1 of the AHL paper: xi = eta * max |Bellman target| of each batch.
name: target_scaled
support:
  _target_: torchrl_ahl.TargetScaledSupport
  v_min: -1.0
  v_max: 1.0
  num_bins: ${network.num_bins}
  sigma_ratio: 0.75
  eta: 1.1
  encoding: hl_gauss
  symlog: false
