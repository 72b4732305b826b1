# Case 1 (linear SDOF): overrides of configs/train.yaml.
trainer:
  max_epochs: 300
  patience: 30
