# Minutes on a laptop CPU: the data preset's subsets, a bounded number of epochs.
data:
  batch_size: 32
trainer:
  check_val_every_n_epoch: 1
  max_epochs: 40
  patience: 8
