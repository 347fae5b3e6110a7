# The plain algorithm: TorchRL's DQNLoss / SACLoss / TD3Loss with a scalar critic.
name: mse
support: null
loss_function: l2
