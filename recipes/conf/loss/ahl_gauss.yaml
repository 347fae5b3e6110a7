# AHL-Gaussian: the interval learned on the projection error, started confined.
name: ahl_gauss
support:
  _target_: torchrl_ahl.AdaptiveSupport
  v_min: -1.0
  v_max: 1.0
  num_bins: ${network.num_bins}
  sigma_ratio: 0.75
  lr: 0.01
  max_grad: 1.0
  targets: outside    # "all": the paper's objective over every target (see AdaptiveSupport)
  track_centre: false
