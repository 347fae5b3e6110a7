# C51 (Bellemare et al. 2017): TorchRL's DistributionalDQNLoss on fixed atoms. DQN only.
name: c51
support: null
num_atoms: 51
v_min: -10.0
v_max: 10.0
