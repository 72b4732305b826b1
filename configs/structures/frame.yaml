# RC-frame structures of case 4 (configs/cases/frame.yaml): storey height m, floor mass kg (each
# of the 3 floors), column depth m (square columns). Training ranges: storey height 3.0-4.0 m,
# floor mass 30-70 t, column depth 0.40-0.60 m; train is a 3-level orthogonal array (L9) of
# them and 3 interior points, val and test lie between its levels (and their periods within
# the training frames' 0.49-0.97 s and 0.13-0.30 s). `range` says whether a frame
# lies inside the training ranges ("in") or which input it takes beyond them (extrapolation,
# scored apart); the simulator reads only its inputs.
# The fixed design (bay 6 m, beams 300 x 550 mm with 3 phi20 top and bottom, 12 column bars at
# 1.6 %, materials of Ang et al. 1981 No. 3) is mcgru.simulate.frame.FrameDesign; a `section`
# mapping of its fields here would override it.
train:
  - {storey_height: 3.0, floor_mass: 3.0e+4, column_depth: 0.40, range: in}
  - {storey_height: 3.0, floor_mass: 5.0e+4, column_depth: 0.50, range: in}
  - {storey_height: 3.0, floor_mass: 7.0e+4, column_depth: 0.60, range: in}
  - {storey_height: 3.5, floor_mass: 3.0e+4, column_depth: 0.50, range: in}
  - {storey_height: 3.5, floor_mass: 5.0e+4, column_depth: 0.60, range: in}
  - {storey_height: 3.5, floor_mass: 7.0e+4, column_depth: 0.40, range: in}
  - {storey_height: 4.0, floor_mass: 3.0e+4, column_depth: 0.60, range: in}
  - {storey_height: 4.0, floor_mass: 5.0e+4, column_depth: 0.40, range: in}
  - {storey_height: 4.0, floor_mass: 7.0e+4, column_depth: 0.50, range: in}
  - {storey_height: 3.25, floor_mass: 4.0e+4, column_depth: 0.55, range: in}
  - {storey_height: 3.75, floor_mass: 6.0e+4, column_depth: 0.45, range: in}
  - {storey_height: 3.5, floor_mass: 5.0e+4, column_depth: 0.50, range: in}
val:
  - {storey_height: 3.2, floor_mass: 4.5e+4, column_depth: 0.48, range: in}
  - {storey_height: 3.8, floor_mass: 3.5e+4, column_depth: 0.52, range: in}
  - {storey_height: 3.4, floor_mass: 6.5e+4, column_depth: 0.58, range: in}
test:
  - {storey_height: 3.3, floor_mass: 5.5e+4, column_depth: 0.42, range: in}
  - {storey_height: 3.6, floor_mass: 4.0e+4, column_depth: 0.56, range: in}
  - {storey_height: 3.9, floor_mass: 6.0e+4, column_depth: 0.46, range: in}
  - {storey_height: 3.2, floor_mass: 6.0e+4, column_depth: 0.55, range: in}
  - {storey_height: 4.3, floor_mass: 5.5e+4, column_depth: 0.50, range: "extrapolation: storey_height > 4.0 m"}
  - {storey_height: 3.5, floor_mass: 8.5e+4, column_depth: 0.35, range: "extrapolation: floor_mass > 70 t, column_depth < 0.40 m"}
