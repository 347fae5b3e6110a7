# AHL-Gaussian as the paper defines it: the half-width learned by gradient descent on the mean
# squared projection error of every Bellman target, started confined. Grow-only in practice and
# centred at the start (see AdaptiveSupport); loss.support.targets=outside is the variant that
# counts only the targets beyond the outer bin centres.
name: ahl_gauss
support:
  _target_: torchrl_ahl.AdaptiveSupport
  v_min: -1.0
  v_max: 1.0
  num_bins: ${network.num_bins}
  sigma_ratio: 0.75
  lr: 0.01
  max_grad: 1.0
  targets: all
  track_centre: false
  centre_momentum: 0.01
  encoding: hl_gauss
  symlog: false
