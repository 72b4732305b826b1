"""Structural simulators: ground acceleration [n, T] (m/s²) in, displacement [n, T] (m) out.

- `mcgru.simulate.linear`: linear SDOF, paper eq. (7), exact for piecewise-linear excitation.
- `mcgru.simulate.bouc_wen`: Bouc-Wen hysteretic SDOF, paper eq. (11)-(12), RK4 with sub-steps.
- `mcgru.simulate.column`: OpenSees RC column (Ang et al. 1981 No. 3), run in worker processes.

Each module has one batch-in/batch-out ``simulate`` in SI units and a ``CODE_VERSION`` that
enters the dataset cache hash; inputs are validated by `mcgru.simulate._inputs.check_batch`.
Import the modules directly: this package imports none of them, so OpenSees loads only with
`mcgru.simulate.column`.
"""
