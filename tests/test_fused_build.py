"""The fused kernels build for an sm_90 GPU (H100) here, without a GPU, and their time loop does
not spill registers.

Triton's interpreter (tests/test_fused_scan.py) checks the arithmetic but compiles nothing: a
kernel can pass there and fail to build for a GPU, or build with its time loop spilling to local
memory (a 6 KB stack per thread, ~100x slower per step, with too few warps at hidden 64).
`fused_scan.compile_for` runs Triton's real compiler (ptxas ships in the wheel) for a GPU target;
`cuobjdump`, shipped beside it, lists the machine code, in which the time loop is the one
backward branch. Runs in a subprocess: this session's TRITON_INTERPRET=1 (set by the interpreter
tests) would make the kernels interpreted functions.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

pytest.importorskip("triton", reason="the fused kernels need triton")

BUILD = textwrap.dedent("""
    import json, os, re, subprocess, sys, tempfile
    import torch, triton
    from mcgru.models import fused_scan

    tools = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin")
    cuobjdump = os.path.join(tools, "cuobjdump")

    def loop_counts(cubin):
        '''Local-memory loads/stores (LDL, STL) and all instructions inside the time loop.'''
        if not os.path.exists(cuobjdump):
            return None
        with tempfile.NamedTemporaryFile(suffix=".cubin") as f:
            f.write(cubin)
            f.flush()
            sass = subprocess.run([cuobjdump, "-sass", f.name], capture_output=True, text=True,
                                  check=True).stdout
        code = [(int(a, 16), text) for a, text in re.findall(r"/\\*([0-9a-f]{4,})\\*/\\s+(.*?);", sass)]
        loops = [(int(m.group(1), 16), a) for a, text in code
                 for m in [re.search(r"BRA\\s+0x([0-9a-f]+)", text)] if m and int(m.group(1), 16) < a]
        assert len(loops) == 1, loops  # one time loop
        start, end = loops[0]
        ops = [re.sub(r"^@!?P\\d+\\s+", "", t).split()[0].split(".")[0] for t in
               [text for a, text in code if start <= a <= end]]
        return {"instructions": len(ops), "local": sum(op in ("LDL", "STL") for op in ops)}

    results = []
    for dtype, hidden, keep in json.loads(sys.argv[1]):
        built = fused_scan.compile_for(getattr(torch, dtype), hidden, keep)
        results.append({"case": [dtype, hidden, keep], **{
            name: {"shared": kernel.metadata.shared, "warps": kernel.metadata.num_warps,
                   "loop": loop_counts(kernel.asm["cubin"])} for name, kernel in built.items()}})
    print(json.dumps(results))
""")


def build(cases: list[tuple[str, int, bool]]) -> list[dict]:
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    env.update(OMP_NUM_THREADS="1", TRITON_DEFAULT_FP_FUSION="1")
    result = subprocess.run([sys.executable, "-c", BUILD, json.dumps(cases)], capture_output=True,
                            text=True, timeout=900, env=env)
    assert result.returncode == 0, result.stderr[-4000:]
    return json.loads(result.stdout.splitlines()[-1])


def assert_no_spills(results: list[dict]) -> None:
    for result in results:
        for name in ("forward", "backward"):
            loop = result[name]["loop"]
            if loop is not None:
                assert loop["local"] == 0, (result["case"], name, loop)


def test_kernels_build_for_sm90_without_spills_at_the_benchmark_size():
    """Hidden 64 (the paper's and the benchmark's) in training; a small bf16 inference build."""
    results = build([("float32", 64, True), ("bfloat16", 16, False)])
    assert_no_spills(results)
    assert all(r[name]["loop"] is None or r[name]["loop"]["instructions"] > 50
               for r in results for name in ("forward", "backward"))  # the loop was found


@pytest.mark.slow
def test_kernels_build_for_sm90_at_other_sizes():
    results = build([("float32", 64, False), ("bfloat16", 64, True), ("float32", 32, True),
                     ("float32", 128, True)])
    assert_no_spills(results[:3])
    assert results[3]["forward"]["shared"] <= 227 * 1024  # H100's limit per block
