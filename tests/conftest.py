"""Session-wide test setup."""

import os

# Triton's interpreter (tests/test_fused_scan.py runs the fused CUDA kernels on CPU tensors) must
# be on before triton is first imported: triton.language's own @jit helpers (tl.zeros, ...) are
# decorated at that import, and other packages (lightning, through torch) import triton while
# the test modules are collected. Nothing else in the suite runs Triton code.
os.environ["TRITON_INTERPRET"] = "1"
