# C51 (Bellemare et al. 2017): TorchRL's DistributionalDQNLoss on fixed atoms. DQN only.
name: c51
support: null
num_atoms: ${network.num_bins}  # as many atoms as the categorical losses have bins
v_min: -10.0
v_max: 10.0
