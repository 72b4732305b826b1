"""Physical constants shared by the package. Public API units are SI: m, s, kg, N, m/s²."""

G = 9.80665
"""Standard gravity, m/s² (PGAs are given in g and converted with this)."""
