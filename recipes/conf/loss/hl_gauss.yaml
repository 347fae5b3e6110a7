# HL-Gauss on a fixed interval (Farebrother et al. 2024; [-10, 10] is their Atari default).
# A per-task tuned interval: loss.support.v_min=-1000 loss.support.v_max=1000
name: hl_gauss
support:
  _target_: torchrl_ahl.FixedSupport
  v_min: -10.0
  v_max: 10.0
  num_bins: ${network.num_bins}
  sigma_ratio: 0.75
  encoding: hl_gauss
  symlog: false
