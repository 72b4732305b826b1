# RC-column structures of the paper (Section 3.3), Tables 8 (train), 9 (validation), 10 (test).
# SI units: height m, mass kg, stiffness N/m, frequency Hz. axial_ratio n = P / (f'c A_g).
# paper_* columns are the tables' values, for comparison with the OpenSees model
# (`mcgru column properties`); the model computes its own mass, stiffness and frequency.
# Table 8 prints 77.0 t for column 6 where its five siblings print 77.06 t (same n = 0.2).

section:                          # the OpenSees section (mcgru.simulate.column.ColumnSection fields, m, Pa)
  transverse_steel_ratio: 0.028   # volumetric ratio of the hoops, PEER SPD entry of Ang et al. 1981 No. 3
  hoop_yield: 3.2e+8              # Pa, PEER SPD (the longitudinal bars' fy is 427 MPa)

train:
  - {index: 1, height_m: 0.8, axial_ratio: 0.2, paper_mass_kg: 77060, paper_stiffness_N_per_m: 330000000, paper_frequency_Hz: 10.41}
  - {index: 2, height_m: 1.04, axial_ratio: 0.2, paper_mass_kg: 77060, paper_stiffness_N_per_m: 150000000, paper_frequency_Hz: 7.01}
  - {index: 3, height_m: 1.28, axial_ratio: 0.2, paper_mass_kg: 77060, paper_stiffness_N_per_m: 80000000, paper_frequency_Hz: 5.13}
  - {index: 4, height_m: 1.52, axial_ratio: 0.2, paper_mass_kg: 77060, paper_stiffness_N_per_m: 47600000, paper_frequency_Hz: 3.96}
  - {index: 5, height_m: 1.76, axial_ratio: 0.2, paper_mass_kg: 77060, paper_stiffness_N_per_m: 30100000, paper_frequency_Hz: 3.17}
  - {index: 6, height_m: 2, axial_ratio: 0.2, paper_mass_kg: 77000, paper_stiffness_N_per_m: 20700000, paper_frequency_Hz: 2.61}
  - {index: 7, height_m: 0.8, axial_ratio: 0.3, paper_mass_kg: 115590, paper_stiffness_N_per_m: 317000000, paper_frequency_Hz: 8.34}
  - {index: 8, height_m: 1.04, axial_ratio: 0.3, paper_mass_kg: 115590, paper_stiffness_N_per_m: 144000000, paper_frequency_Hz: 5.64}
  - {index: 9, height_m: 1.28, axial_ratio: 0.3, paper_mass_kg: 115590, paper_stiffness_N_per_m: 76800000, paper_frequency_Hz: 4.10}
  - {index: 10, height_m: 1.52, axial_ratio: 0.3, paper_mass_kg: 115590, paper_stiffness_N_per_m: 45600000, paper_frequency_Hz: 3.16}
  - {index: 11, height_m: 1.76, axial_ratio: 0.3, paper_mass_kg: 115590, paper_stiffness_N_per_m: 29200000, paper_frequency_Hz: 2.53}
  - {index: 12, height_m: 2, axial_ratio: 0.3, paper_mass_kg: 115590, paper_stiffness_N_per_m: 19800000, paper_frequency_Hz: 2.08}
  - {index: 13, height_m: 0.8, axial_ratio: 0.4, paper_mass_kg: 154120, paper_stiffness_N_per_m: 304000000, paper_frequency_Hz: 7.07}
  - {index: 14, height_m: 1.04, axial_ratio: 0.4, paper_mass_kg: 154120, paper_stiffness_N_per_m: 138000000, paper_frequency_Hz: 4.76}
  - {index: 15, height_m: 1.28, axial_ratio: 0.4, paper_mass_kg: 154120, paper_stiffness_N_per_m: 73500000, paper_frequency_Hz: 3.47}
  - {index: 16, height_m: 1.52, axial_ratio: 0.4, paper_mass_kg: 154120, paper_stiffness_N_per_m: 43500000, paper_frequency_Hz: 2.67}
  - {index: 17, height_m: 1.76, axial_ratio: 0.4, paper_mass_kg: 154120, paper_stiffness_N_per_m: 27800000, paper_frequency_Hz: 2.14}
  - {index: 18, height_m: 2, axial_ratio: 0.4, paper_mass_kg: 154120, paper_stiffness_N_per_m: 18700000, paper_frequency_Hz: 1.76}
  - {index: 19, height_m: 0.8, axial_ratio: 0.5, paper_mass_kg: 192650, paper_stiffness_N_per_m: 291000000, paper_frequency_Hz: 6.19}
  - {index: 20, height_m: 1.04, axial_ratio: 0.5, paper_mass_kg: 192650, paper_stiffness_N_per_m: 132000000, paper_frequency_Hz: 4.16}
  - {index: 21, height_m: 1.28, axial_ratio: 0.5, paper_mass_kg: 192650, paper_stiffness_N_per_m: 70000000, paper_frequency_Hz: 3.03}
  - {index: 22, height_m: 1.52, axial_ratio: 0.5, paper_mass_kg: 192650, paper_stiffness_N_per_m: 41400000, paper_frequency_Hz: 2.33}
  - {index: 23, height_m: 1.76, axial_ratio: 0.5, paper_mass_kg: 192650, paper_stiffness_N_per_m: 26300000, paper_frequency_Hz: 1.86}
  - {index: 24, height_m: 2, axial_ratio: 0.5, paper_mass_kg: 192650, paper_stiffness_N_per_m: 17700000, paper_frequency_Hz: 1.53}
  - {index: 25, height_m: 0.8, axial_ratio: 0.6, paper_mass_kg: 231180, paper_stiffness_N_per_m: 277000000, paper_frequency_Hz: 5.51}
  - {index: 26, height_m: 1.04, axial_ratio: 0.6, paper_mass_kg: 231180, paper_stiffness_N_per_m: 125000000, paper_frequency_Hz: 3.70}
  - {index: 27, height_m: 1.28, axial_ratio: 0.6, paper_mass_kg: 231180, paper_stiffness_N_per_m: 66400000, paper_frequency_Hz: 2.70}
  - {index: 28, height_m: 1.52, axial_ratio: 0.6, paper_mass_kg: 231180, paper_stiffness_N_per_m: 39100000, paper_frequency_Hz: 2.07}
  - {index: 29, height_m: 1.76, axial_ratio: 0.6, paper_mass_kg: 231180, paper_stiffness_N_per_m: 24800000, paper_frequency_Hz: 1.65}
  - {index: 30, height_m: 2, axial_ratio: 0.6, paper_mass_kg: 231180, paper_stiffness_N_per_m: 16600000, paper_frequency_Hz: 1.35}
val:
  - {index: 1, height_m: 1.8, axial_ratio: 0.25, paper_mass_kg: 96330, paper_stiffness_N_per_m: 27900000, paper_frequency_Hz: 2.71}
  - {index: 2, height_m: 1.5, axial_ratio: 0.55, paper_mass_kg: 211920, paper_stiffness_N_per_m: 41900000, paper_frequency_Hz: 2.24}
  - {index: 3, height_m: 1.9, axial_ratio: 0.35, paper_mass_kg: 134860, paper_stiffness_N_per_m: 22500000, paper_frequency_Hz: 2.06}
test:
  - {index: 1, height_m: 1.6, axial_ratio: 0.38, paper_mass_kg: 146420, paper_stiffness_N_per_m: 37600000, paper_frequency_Hz: 2.55}
  - {index: 2, height_m: 2.1, axial_ratio: 0.65, paper_mass_kg: 250450, paper_stiffness_N_per_m: 13700000, paper_frequency_Hz: 1.18}
  - {index: 3, height_m: 2.1, axial_ratio: 0.15, paper_mass_kg: 57800, paper_stiffness_N_per_m: 18300000, paper_frequency_Hz: 2.83}
  - {index: 4, height_m: 2.1, axial_ratio: 0.1, paper_mass_kg: 38530, paper_stiffness_N_per_m: 18700000, paper_frequency_Hz: 3.51}
  - {index: 5, height_m: 1, axial_ratio: 0.45, paper_mass_kg: 173390, paper_stiffness_N_per_m: 151000000, paper_frequency_Hz: 4.71}
