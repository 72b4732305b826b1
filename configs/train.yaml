# Training defaults. The keys here are the schema that mcgru.config validates every layer against:
# configs/models/<model>.yaml (model section) <- configs/train/<case>.yaml
# <- configs/train/presets/<preset>.yaml <- configs/tuned/<case>-<model>.yaml (--tuned) <- --set.
seed: 0
data:
  batch_size: 64
  num_workers: 0
  data_dir: null               # null: the data package's default (data/)
  ground_motion_set: farfield  # test records: farfield | nearfield | nearfield_pulse | nearfield_no_pulse
  fixed_structure: null        # a case's fixed structure (e.g. baseline) for the GRU/LSTM baselines
  sign_flip: false             # training augmentation: (-ground motion, -response), exact for systems at rest
  train_window: null           # train on the first N steps of each sample (exact from rest); null: all T
  structure_scaling: linear    # linear | log: mass and stiffness (or their logs) mapped to [-1, 1]
optim:                         # Adam on MSE of the normalised displacement, as in the paper
  lr: 1.0e-3
  weight_decay: 0.0
  scheduler: none              # none | cosine | plateau
  gradient_clip_val: null      # e.g. 1.0 clips the gradient norm
trainer:                       # passed to lightning.pytorch.Trainer
  max_epochs: 300
  patience: 30                 # EarlyStopping on val/loss, counted in validations
  check_val_every_n_epoch: 1   # validate (and checkpoint, early-stop) every N epochs
  max_time: null               # wall-clock budget DD:HH:MM:SS: stops at the first batch past it, tests the best checkpoint
  accelerator: auto
  devices: 1
  strategy: auto               # ddp | ddp_spawn for several devices or CPU processes
  precision: 32-true
  log_every_n_steps: 10
tracking:
  tracking_uri: sqlite:///mlruns/mlflow.db
  artifact_location: null      # null: <folder of the sqlite file>/artifacts (server default otherwise)
  checkpoint_dir: null         # null: <folder of the sqlite file>/checkpoints (./mlruns/checkpoints otherwise)
  experiment: mcgru
