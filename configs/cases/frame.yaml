# Case 4 (issue 20): a 3-storey, 1-bay RC moment frame in OpenSees (docs/frame.md).
# Structures are (storey height, floor mass, column depth); the network is fed the floor mass,
# the storey height and the periods of modes 1 and 2 after gravity (mcgru.simulate.frame.features);
# the responses are the three floors' displacements relative to the ground, and the drift is the
# largest |inter-storey drift| (u_k - u_{k-1}) / h.
simulator:
  name: frame               # mcgru.simulate.frame (analyses in worker processes)
  params:
    time_limit_s: 120.0     # wall-clock limit per analysis -> "timeout" (a 30 s record takes ~3-4 s)
    collapse_drift: 0.10    # largest |inter-storey drift| beyond which an analysis "collapsed"
    geometric_transformation: pdelta   # of the columns; linear: no P-Delta (ablations only)
truncation_drift: 0.05      # histories are kept up to the first step with inter-storey drift > 5 %
damage_states:              # `mcgru fragility`: a state is passed when the peak drift (largest inter-storey drift) exceeds its drift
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
pga_g: [0.1, 0.2, 0.35, 0.5]
structures:
  source: frame             # configs/structures/frame.yaml
  tables: {train: train, val: val, test: test}
fixed_structures:           # the GRU/LSTM baselines: one in-range test frame
  baseline: test/2
chunk_size: 8
presets:
  paper:                    # 960 / 192 / 144 analyses: 37m50s from empty on shared cores, ~22.5 min idle (docs/frame.md, "Cost")
    structures: {train: all, val: all, test: all}
    records: {train: all, val: all, test: all}
  quick:                    # 48 / 12 / 72 analyses: built in 2 min 52 s on 2 shared cores
    structures:
      train: [1, 3, 5, 7, 9, 12]
      val: all
      test: all
    records: {train: 4, val: 2, test: 6}
    pga_g: [0.2, 0.4]
  smoke:                    # 2 / 1 / 1 analyses of 30 s: seconds, for tests
    structures: {train: [12], val: [1], test: [2]}
    records: {train: 2, val: 1, test: 1}
    pga_g: [0.2]
    chunk_size: 1
