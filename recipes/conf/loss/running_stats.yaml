# Running mean +- k running std of the Bellman targets.
name: running_stats
support:
  _target_: torchrl_ahl.RunningStatsSupport
  v_min: -1.0
  v_max: 1.0
  num_bins: ${network.num_bins}
  sigma_ratio: 0.75
  k: 3.0
  momentum: 0.01
  encoding: hl_gauss
  symlog: false
