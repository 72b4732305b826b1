# Seconds, for tests: tiny network, two epochs.
model:
  hidden_size: 8
  num_layers: 1
data:
  batch_size: 4
trainer:
  devices: 1  # one process: seconds, not the spawn of one per core
  check_val_every_n_epoch: 1
  max_epochs: 2
  patience: 2
  log_every_n_steps: 1
