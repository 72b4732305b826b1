"""Case 4 RC frame (OpenSees) against calculations written here, independently of the model:
periods against an elastic matrix model, the pushover's strength against plastic mechanisms,
a small-amplitude transient against modal superposition; statuses and the case's commands."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import linalg, signal

from mcgru.simulate import _frame_model as fm
from mcgru.units import G

DESIGN = fm.DESIGN
MATERIALS = fm.ColumnSection()  # f'c, fy, Es of every member
FRAMES = [(3.5, 50e3, 0.50), (3.0, 30e3, 0.40), (4.0, 80e3, 0.60)]  # storey height m, floor mass kg, column depth m


@pytest.fixture(scope="module")
def ops():
    ops = fm.import_opensees()
    ops.logFile("/dev/null", "-noEcho")
    yield ops
    ops.wipe()


# --- the frame by hand: sections, elastic matrices, plastic moments --------------------------

def column_geometry(depth):
    """(width, depth, [(y, bar area)]) of a column: 12 bars, 4 per face, at the design's ratio."""
    bar = DESIGN.column_steel_ratio * depth**2 / 12
    y = depth / 2 - DESIGN.cover - DESIGN.hoop_diameter - math.sqrt(4 * bar / math.pi) / 2
    return depth, depth, [(y, 4 * bar), (-y, 4 * bar), (y / 3, 2 * bar), (-y / 3, 2 * bar)]


def beam_geometry():
    bar = DESIGN.beam_bars * math.pi * DESIGN.beam_bar_diameter**2 / 4
    y = DESIGN.beam_depth / 2 - DESIGN.cover - DESIGN.hoop_diameter - DESIGN.beam_bar_diameter / 2
    return DESIGN.beam_width, DESIGN.beam_depth, [(y, bar), (-y, bar)]


def elastic_section(width, depth, bars):
    """(EA N, EI N·m²) of the uncracked section at the initial moduli E_c = 5000 sqrt(f'c) MPa
    (Mander et al. 1988, the model's Concrete04) and E_s, the bars added to the gross concrete
    section (a fibre section's bars lie over its concrete patches, as in the column's)."""
    ec, es = 5000e6 * math.sqrt(MATERIALS.fc / 1e6), MATERIALS.steel_modulus
    ea = ec * width * depth + es * sum(a for _, a in bars)
    ei = ec * width * depth**3 / 12 + es * sum(a * y**2 for y, a in bars)
    return ea, ei


def frame_element(ea, ei, length, vertical):
    """Global 6x6 stiffness of an Euler-Bernoulli frame element (u, v, θ at both ends)."""
    k = np.zeros((6, 6))
    a, b, c, d = ea / length, 12 * ei / length**3, 6 * ei / length**2, ei / length
    local = np.array([[a, 0, 0, -a, 0, 0], [0, b, c, 0, -b, c], [0, c, 4 * d, 0, -c, 2 * d],
                      [-a, 0, 0, a, 0, 0], [0, -b, -c, 0, b, -c], [0, c, 2 * d, 0, -c, 4 * d]])
    if not vertical:
        return local
    rotation = np.zeros((6, 6))  # local x along +y (global)
    for i in (0, 3):
        rotation[i:i + 3, i:i + 3] = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]
    k[:] = rotation.T @ local @ rotation
    return k


def lateral_matrices(storey_height, floor_mass, column_depth):
    """(K [6, 6] N/m, M [6, 6] kg) on the 6 horizontal DOFs of the floor nodes (left, right of
    floors 1-3), rotations and vertical DOFs condensed out (they carry no mass)."""
    n_free = 6  # nodes: floors 1-3, left then right
    k = np.zeros((3 * n_free, 3 * n_free))

    def dofs(floor, side):
        return [] if floor == 0 else list(range(3 * (2 * (floor - 1) + side), 3 * (2 * (floor - 1) + side) + 3))

    column = elastic_section(*column_geometry(column_depth))
    beam = elastic_section(*beam_geometry())
    for floor in range(1, 4):
        for side in (0, 1):
            ke = frame_element(*column, storey_height, vertical=True)
            ends = [None] * 3 + dofs(floor, side) if floor == 1 else dofs(floor - 1, side) + dofs(floor, side)
            for i, gi in enumerate(ends):
                for j, gj in enumerate(ends):
                    if gi is not None and gj is not None:
                        k[gi, gj] += ke[i, j]
        ke = frame_element(*beam, DESIGN.bay_width, vertical=False)
        ends = dofs(floor, 0) + dofs(floor, 1)
        k[np.ix_(ends, ends)] += ke
    lateral = np.arange(0, 3 * n_free, 3)
    other = np.setdiff1d(np.arange(3 * n_free), lateral)
    condensed = (k[np.ix_(lateral, lateral)]
                 - k[np.ix_(lateral, other)] @ np.linalg.solve(k[np.ix_(other, other)], k[np.ix_(other, lateral)]))
    return condensed, np.eye(n_free) * floor_mass / 2


def matrix_modes(storey_height, floor_mass, column_depth):
    """(ω [6] rad/s, mode shapes [6, 6] mass-normalised, K, M) of the matrix model."""
    k, m = lateral_matrices(storey_height, floor_mass, column_depth)
    omega2, shapes = linalg.eigh(k, m)
    return np.sqrt(omega2), shapes, k, m


def plastic_moment(width, depth, bars, axial):
    """M_p (N·m) about the centroid at axial compression ``axial`` (N): ACI 318 rectangular
    stress block (0.85 f'c over β₁ c, β₁ = 0.85 for f'c ≤ 28 MPa, ε_cu = 0.003), bars elastic-
    perfectly plastic (f_y, E_s), neutral axis by bisection."""
    fc, fy, es = MATERIALS.fc, MATERIALS.fy, MATERIALS.steel_modulus

    def forces(c):
        block = min(0.85 * c, depth)
        concrete = 0.85 * fc * width * block
        steel = [a * float(np.clip(es * 0.003 * (c - (depth / 2 - y)) / c, -fy, fy)) for y, a in bars]
        return concrete + sum(steel), concrete * (depth / 2 - block / 2) + sum(f * y for f, (y, _) in zip(steel, bars))

    low, high = 1e-4, 3 * depth
    for _ in range(100):
        c = (low + high) / 2
        low, high = (c, high) if forces(c)[0] < axial else (low, c)
    return forces(c)[1]


def mechanism_base_shear(storey_height, floor_mass, column_depth):
    """Least base shear (N) over the sway mechanisms j = 1..3 under lateral loads ∝ floor
    number: storeys 1..j rotate by θ, the floors above translate (virtual work). Hinges: column
    bases, beam ends at floors below j, and at floor j the column tops (j < 3) or the weaker of
    the beam ends and the column tops (roof). Columns at their gravity axial load."""
    beam = plastic_moment(*beam_geometry(), 0.0)
    column = [plastic_moment(*column_geometry(column_depth), (3 - k) * floor_mass * G / 2) for k in range(3)]
    shears = []
    for j in (1, 2, 3):
        work = sum(i * min(i, j) * storey_height for i in (1, 2, 3)) / 6  # per unit V and θ
        top = 2 * column[j - 1] if j < 3 else 2 * min(column[2], beam)
        shears.append((2 * column[0] + 2 * beam * (j - 1) + top) / work)
    return min(shears)


# --- the checks --------------------------------------------------------------------------------

@pytest.mark.parametrize("frame", FRAMES)
def test_periods_match_the_matrix_model(ops, frame):
    """OpenSees eigen of the unloaded frame (initial section stiffness) against the condensed
    matrix model: every one of the three lateral modes within 2 %."""
    fm.build(ops, *frame, gravity=False)
    opensees = fm.periods(ops, 3)
    omega, *_ = matrix_modes(*frame)
    np.testing.assert_allclose(opensees, 2 * np.pi / omega[:3], rtol=0.02)


def test_gravity_and_p_delta_lengthen_the_periods(ops):
    """After gravity the tangent (P-Delta, concrete under load) is softer: a longer first period,
    by more with P-Delta than without."""
    frame = FRAMES[2]
    fm.build(ops, *frame, gravity=False)
    unloaded = fm.periods(ops, 1)[0]
    loaded = fm.properties(*frame)[0]
    linear = fm.properties(*frame, geometric_transformation="linear")[0]
    assert unloaded < linear < loaded < 1.1 * unloaded


@pytest.mark.parametrize("frame", FRAMES[:2])
def test_pushover_strength_matches_the_plastic_mechanism(frame):
    """Base shear of an inverted-triangle pushover (no P-Delta, so that the mechanism's load is a
    plateau) at 2 % roof drift against the least mechanism of `mechanism_base_shear`, within
    15 %: the fibre model has what the hand estimate leaves out, strain hardening of the bars
    (Steel02, b ≈ 1.2 %), the confined core's strength, a distributed plasticity that has not
    fully formed every hinge, the change of the columns' axial loads by overturning."""
    drift, shear = fm.pushover(*frame, roof_drift=0.02, geometric_transformation="linear")
    assert drift[-1] == pytest.approx(0.02, rel=1e-6)
    hand = mechanism_base_shear(*frame)
    assert shear[-1] == pytest.approx(hand, rel=0.15)
    elastic = shear[1] / drift[1]  # the initial stiffness: the response is far from elastic
    assert shear[-1] < 0.5 * elastic * 0.02


def test_small_transient_matches_modal_superposition(ops):
    """A 0.02 g record (the uncracked, elastic range: roof 6 mm) on the unloaded frame against modal
    superposition of the matrix model's modes (scipy lsim per mode, Rayleigh damping 5 % on
    modes 1 and 2): every floor's history with R² ≥ 0.99."""
    from mcgru.data import groundmotions

    frame = FRAMES[0]
    dt = groundmotions.DT
    record = groundmotions.load_set("farfield").acceleration[0, :500] * 0.02  # at PGA 1 g: 0.02 g
    floors, status, _ = fm.transient(ops, record, dt, *frame, time_limit_s=60, collapse_drift=0.1, gravity=False)
    assert status == "ok"

    omega, shapes, _, m = matrix_modes(*frame)
    a0, a1 = 2 * 0.05 * omega[0] * omega[1] / (omega[0] + omega[1]), 2 * 0.05 / (omega[0] + omega[1])
    zeta = a0 / (2 * omega) + a1 * omega / 2
    participation = shapes.T @ m @ np.ones(6)
    time = np.arange(len(record)) * dt
    nodes = np.zeros((len(record), 6))
    for n in range(6):
        oscillator = ([[0, 1], [-omega[n] ** 2, -2 * zeta[n] * omega[n]]], [[0], [-participation[n]]], [[1, 0]], [[0]])
        nodes += np.outer(signal.lsim(oscillator, record, time)[1], shapes[:, n])
    reference = (nodes[:, 0::2] + nodes[:, 1::2]) / 2  # floor means of the left and right nodes
    for floor in range(3):
        residual = np.sum((floors[:, floor] - reference[:, floor]) ** 2)
        r2 = 1 - residual / np.sum((reference[:, floor] - reference[:, floor].mean()) ** 2)
        assert r2 >= 0.99, (floor, r2)
    assert np.abs(reference).max() > 1e-4  # the record moved the frame


# --- the simulator's statuses and the case's commands ------------------------------------------

def _pulse(n_steps, pga_g, period_s=0.6, dt=0.02):
    """One full sine acceleration pulse then rest, peak ``pga_g`` (m/s²)."""
    t = np.arange(n_steps) * dt
    return np.where(t < period_s, np.sin(2 * np.pi * t / period_s), 0.0) * pga_g * G


def test_statuses_through_the_runner():
    """ok, collapsed (history up to the first step past the inter-storey collapse drift, NaN
    after), failed (unreachable tolerance) and timeout (no time), each once per row."""
    from mcgru.simulate import frame

    structure = dict(storey_height=[3.5, 3.5], floor_mass=[5e4, 5e4], column_depth=[0.5, 0.5])
    records = np.stack([_pulse(150, 0.05), _pulse(150, 20.0)])
    results = {row: (floors, status) for row, floors, status, _ in
               frame.simulate_iter(records, 0.02, **structure, workers=2, collapse_drift=0.05)}
    assert [results[row][1] for row in (0, 1)] == ["ok", "collapsed"]
    ok, collapsed = results[0][0], results[1][0]
    assert ok.shape == (150, 3) and np.all(np.isfinite(ok)) and 0 < np.abs(ok).max() < 0.05
    last = np.where(np.isfinite(collapsed[:, 0]))[0][-1]
    assert np.all(np.isnan(collapsed[last + 1:])) and last + 1 < 150
    drifts = np.abs(np.diff(collapsed[:last + 1], axis=1, prepend=0.0)).max(axis=1) / 3.5
    assert drifts[-1] > 0.05 >= drifts[-2]
    one = {k: v[:1] for k, v in structure.items()}
    for options, expected in (({"tolerance": 1e-300}, "failed"), ({"time_limit_s": 0.0}, "timeout")):
        [(_, floors, status, reason)] = list(frame.simulate_iter(records[:1], 0.02, **one, workers=1, **options))
        assert status == expected and reason and np.all(np.isnan(floors))


def test_bad_input_is_refused_before_any_analysis():
    from mcgru.simulate import frame

    with pytest.raises(ValueError, match="column_depth"):
        frame.simulate_iter(np.zeros((1, 10)), 0.02, storey_height=3.5, floor_mass=5e4, column_depth=3.0)
    with pytest.raises(ValueError, match="geometric_transformation"):
        frame.features(3.5, 5e4, 0.5, geometric_transformation="corotational")


@pytest.fixture(scope="module")
def smoke_build(tmp_path_factory):
    """`mcgru data frame --preset smoke` into a folder of its own: (folder, exit code, printed)."""
    import contextlib
    import io

    from mcgru.cli import main

    root = tmp_path_factory.mktemp("frame")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(["data", "frame", "--preset", "smoke", "--data-dir", str(root / "data")])
    return root, code, printed.getvalue()


def test_smoke_build_prints_the_status_counts_of_every_structure(smoke_build):
    """The summary has one row per structure with its count of each status (the smoke preset:
    train/12 x 2 records, val/1 and test/2 x 1, at 0.2 g: all ok)."""
    root, code, printed = smoke_build
    assert code == 0 and list((root / "data").glob("frame-smoke-*.h5"))
    lines = printed.splitlines()
    header = next(line.split() for line in lines if line.startswith("split structure"))
    names = header[header.index("n"):header.index("n") + 6]  # after the 3 inputs (value and unit each)
    assert names == ["n", "ok", "trunc", "coll", "fail", "tout"]
    counts = {}
    for line in lines:
        fields = line.split()
        if fields and fields[0] in ("train", "val", "test") and len(fields) > 10 and "/" in fields[1]:
            values = dict(zip(names, fields[5:11]))  # split, structure, 3 input values, the counts
            counts[fields[1]] = tuple(int(values[key]) for key in ("n", "ok", "coll", "fail", "tout"))
    assert counts == {"train/12": (2, 2, 0, 0, 0), "val/1": (1, 1, 0, 0, 0), "test/2": (1, 1, 0, 0, 0)}


def test_smoke_training_scores_every_floor(smoke_build, one_thread):
    from mlflow.tracking import MlflowClient

    from mcgru.cli import main

    root, code, _ = smoke_build
    assert code == 0
    uri = f"sqlite:///{root}/mlflow.db"
    assert main(["train", "frame", "--preset", "smoke", "--set", f"data.data_dir={root / 'data'}",
                 "--set", f"tracking.tracking_uri={uri}"]) == 0
    client = MlflowClient(uri)
    [run] = client.search_runs([client.get_experiment_by_name("mcgru").experiment_id])
    assert run.info.status == "FINISHED"
    for floor in (1, 2, 3):
        assert math.isfinite(run.data.metrics[f"test/floor_{floor}/mae"])
