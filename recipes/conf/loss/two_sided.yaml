# The two-sided learned support: each end grows by the distance to the targets beyond it and
# shrinks, after `patience` calm updates, to `margin` bins beyond the targets (see
# TwoSidedAdaptiveSupport). No range to choose: started at [-1, 1] on every task, or, with
# loss.support.initial=first_batch, placed on the first batch's targets ([-1, 1] then decodes
# the untrained critic and gives the width used if that batch has no resolvable spread).
name: two_sided
support:
  _target_: torchrl_ahl.TwoSidedAdaptiveSupport
  v_min: -1.0
  v_max: 1.0
  num_bins: ${network.num_bins}
  sigma_ratio: 0.75
  coverage: 0.99
  grow_rate: 1.0
  shrink_rate: 0.01
  shrink_slack: 0.02
  patience: 1000
  initial: interval
  encoding: hl_gauss
  symlog: false
