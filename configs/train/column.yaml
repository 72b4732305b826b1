# Case 3 (OpenSees RC column): overrides of the schema's defaults (mcgru.config), measured on the
# quick preset and at the paper's scale (docs/column.md, "Training recipe", "Paper scale on a
# CPU"). Whole records: the late free vibration and the
# residual drift of the columns, most of the response of the heavy and slender ones, are only learnt
# from whole records (10 s windows, exact for the SDOF cases, scored R² 0.0-0.2 on test column 2).
# Sign flip (exact for every case); the features log-scaled as the column declares them (mass
# and stiffness span a factor of 6 and 25 across the columns, mcgru.simulate.column); a cosine
# schedule; gradient clipping (large, residual-laden responses).
data:
  batch_size: 32
  sign_flip: true
optim:
  lr: 3.0e-3
  scheduler: cosine
# The paper preset (3000 samples, 94 steps of 32 per epoch): cosine over 120 epochs, from the
# learning curves at that scale (val R² 0.93 at 40 epochs, 0.96 at 120; test columns 1-5 at or
# above Table 11 after 120, not after 60). About 12-16 s per epoch on 2 CPU cores (2 DDP
# processes), so ~30 min; max_time is a guard, not the schedule.
trainer:
  gradient_clip_val: 1.0
  max_epochs: 120
  patience: 40
  max_time: "00:01:15:00"
# The case's own settings for a preset, over configs/train/presets/<preset>.yaml; under
# `fixed_structure`, those of a run on the fixed structure alone (data.fixed_structure: the GRU /
# LSTM baselines of Table 12), whose 100 paper samples make 4 steps an epoch: both sit on a
# plateau for hundreds of epochs (val R² ~0.2) before they learn; with patience 100 the LSTM
# stopped there at epoch 140 (test R² 0.03), with 300 it reached 0.23 after 1000 epochs.
presets:
  paper:
    fixed_structure:
      trainer:
        max_epochs: 1000
        patience: 300
        max_time: "00:02:00:00"
  quick:
    trainer:
      max_epochs: 75
      patience: 40
      max_time: "00:00:25:00"
    fixed_structure:  # 20 samples, one step an epoch (GRU scored R² 0.00 after 40)
      trainer:
        max_epochs: 800
        patience: 200
        max_time: "00:00:14:00"
