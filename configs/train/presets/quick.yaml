# Minutes on a laptop CPU: the data preset's subsets, a bounded number of epochs.
data:
  batch_size: 32
trainer:
  max_epochs: 40
  patience: 8
