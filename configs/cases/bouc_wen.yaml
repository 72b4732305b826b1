# Case 2 of the paper (Section 3.2): Bouc-Wen hysteretic SDOF oscillator, eq. (11)-(12).
# Read and validated by mcgru.data.cases; `mcgru data bouc_wen --preset ...` builds the dataset.
paper_case: 2             # its number in the paper: the order cases are listed in
simulator:
  name: bouc_wen            # mcgru.simulate.bouc_wen (restoring force in kN inside eq. 12)
  params:
    damping_ratio: 0.05     # the paper does not state the damping: 5 % of critical
    alpha: 1.0              # eq. (12) parameters of the paper
    beta: 2.0
    n: 3.0
pga_g: [0.2, 0.4, 0.6, 0.8, 1.0]
structures:
  source: sdof              # configs/structures/sdof.yaml
  tables: {train: table1, val: table2, test: table2}
fixed_structures:           # one structure in every split, for the GRU/LSTM baselines
  baseline: table2/53       # k = 90 kN/m, m = 220 kg (the baseline structure of Table 6)
chunk_size: 1000            # analyses per saved chunk of a build (resume granularity)
presets:
  paper:                    # the paper's protocol: 2500 / 5120 / 1920 samples
    structures: {train: all, val: all, test: all}
    records: {train: all, val: all, test: all}
  quick:                    # 900 / 360 / 270 samples: trains in minutes on a laptop CPU
    structures:
      train: [1, 3, 5, 11, 13, 15, 21, 23, 25]   # Table 1: k 30/40/65 kN/m x m 120/160/240 kg
      val: [1, 8, 19, 29, 36, 46, 53, 57, 64]    # Table 2: corners and inside of the grid
      test: [1, 8, 19, 29, 36, 46, 53, 57, 64]
    records: {train: all, val: 8, test: all}
  smoke:                    # 8 / 4 / 8 samples: seconds, for tests
    structures: {train: [1, 25], val: [53], test: [8, 53]}
    records: {train: 2, val: 2, test: 2}
    pga_g: [0.2, 1.0]
