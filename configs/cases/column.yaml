# Case 3 of the paper (Section 3.3): RC column (Ang et al. 1981 No. 3) in OpenSees.
# Structures are (height, axial ratio) of Tables 8-10; the network's structural inputs are the
# model's mass and initial lateral stiffness (mcgru.simulate.column.properties).
# Read and validated by mcgru.data.cases; `mcgru data column --preset ...` builds the dataset.
paper_case: 3             # its number in the paper: the order cases are listed in
simulator:
  name: column              # mcgru.simulate.column (analyses in worker processes)
  params:
    time_limit_s: 60.0      # wall-clock limit per analysis -> status "timeout"
    collapse_drift: 0.10    # |top displacement| / height beyond which an analysis "collapsed"
    geometric_transformation: pdelta   # pdelta | linear (no P-Delta moment: ablations only)
truncation_drift: 0.05      # every history is kept up to the first step with |drift| > this; a
                            # validity mask marks the rest (training and scores use valid steps)
damage_states:              # `mcgru fragility`: a state is passed when the peak drift (|top displacement| / height of the column) exceeds its drift
  - name: IO
    drift: 0.01
    source: "FEMA 356 (2000) Table C1-3, concrete frames: Immediate Occupancy, 1 % transient drift"
  - name: LS
    drift: 0.02
    source: "FEMA 356 (2000) Table C1-3, concrete frames: Life Safety, 2 % transient drift"
  - name: CP
    drift: 0.04
    source: "FEMA 356 (2000) Table C1-3, concrete frames: Collapse Prevention, 4 % transient drift"
  - name: collapse
    drift: 0.05
    source: "this case's truncation_drift: past it the history is not kept nor trained on (collapse, for the surrogate)"
pga_g: [0.1, 0.2, 0.3, 0.4, 0.5]
structures:
  source: column            # configs/structures/column.yaml
  tables: {train: train, val: val, test: test}
fixed_structures:           # one structure in every split, for the GRU/LSTM baselines
  baseline: test/2          # H = 2.1 m, n = 0.65: "column 2" of Tables 10-12
chunk_size: 8               # completed analyses per saved part (what an interruption can lose)
presets:
  paper:                    # the paper's protocol: 3000 / 240 / 150 samples
    structures: {train: all, val: all, test: all}
    records: {train: all, val: all, test: all}
  quick:                    # 300 / 60 / 150 analyses: minutes to build and to train on a CPU
    structures:             # Table 8, a checkerboard of its 6 heights x 5 axial ratios: every
      train: [2, 4, 6, 7, 9, 11, 14, 16, 18, 19, 21, 23, 26, 28, 30]   # height and ratio, both tall corners
      val: all
      test: all
    records: {train: 4, val: 4, test: all}
  smoke:                    # 2 / 1 / 1 analyses: seconds, for tests
    structures: {train: [7], val: [1], test: [1]}
    records: {train: 2, val: 1, test: 1}
    pga_g: [0.2]
    chunk_size: 1
