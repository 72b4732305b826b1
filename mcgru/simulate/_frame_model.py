"""OpenSees model of a 2-D, 3-storey, 1-bay reinforced-concrete moment frame and its analyses.

Everything here runs inside one process's global OpenSees domain: call it from a worker process
(see `mcgru.simulate.frame`), never from two threads. OpenSees is imported lazily
(`mcgru.simulate._opensees.import_opensees`).

Model (units inside OpenSees: N, m, s, Pa), described with its sources in docs/frame.md:

* nodes: bases 1 (x = 0) and 2 (x = bay width), fixed; floor k = 1..3 at y = k·h has a left node
  ``10k + 1`` and a right node ``10k + 2``;
* members: force-based elements (``forceBeamColumn``, `N_INTEGRATION_POINTS` Gauss-Lobatto
  points), ``PDelta`` columns, ``Linear`` beams; 2-D fibre sections with a Mander-confined core
  and unconfined cover (``Concrete04``: Popovics curve, Karsan-Jirsa unloading, and a tension
  branch so that the uncracked frame is elastic at small amplitudes), ``Steel02`` bars. Columns
  square, ``column_depth`` wide, 12 bars (4 per face) at the ratio `FrameDesign.column_steel_ratio`;
  beams `FrameDesign.beam_width` x `FrameDesign.beam_depth` with equal top and bottom bars;
* each floor's mass lumped half at each of its two nodes, horizontal only; its weight applied
  at the same nodes first (10 load steps; the beams carry no gravity moment), then uniform
  horizontal excitation with 5 % Rayleigh damping on modes 1 and 2 (mass and initial
  stiffness), Newmark average acceleration and the retry ladder the column uses too
  (`mcgru.simulate._opensees`).

A floor's displacement is the mean of its two nodes' horizontal displacements relative to the
ground; the drift is the largest |inter-storey drift| (u_k − u_{k−1}) / h.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from mcgru.simulate import _column_model as column_model
from mcgru.simulate import _opensees as driver
from mcgru.simulate._column_model import ColumnSection, mander_confined
from mcgru.simulate._opensees import import_opensees
from mcgru.units import G

N_STOREYS = 3
N_INTEGRATION_POINTS = 4
"""Gauss-Lobatto points of every element: end weights L / 12 (0.25-0.35 m for the columns,
0.5 m for the beams), the order of their plastic-hinge lengths; the remaining mismatch is
regularised in the core's crushing strain (`regularised_crushing_strain`)."""
ELEMENT_ITERATIONS, ELEMENT_TOLERANCE = 50, 1e-12
CORE_FIBRES = 10
"""Fibre layers through the core's depth (and along each side cover): 20 change the peak floor
displacements by 0.2 % and cost 37 % more time per analysis."""
GRAVITY_STEPS = 10
DAMPING_RATIO = 0.05
SUBSTEPS = 2
"""Newmark steps per record step (dt = 0.02 s / 2; period error of the third mode, ~0.07 s at
the stiffest frame, about 2 %: Chopra 2012 Fig. 5.5.2)."""
DEFAULT_TOLERANCE = 1e-8
TRANSFORMATIONS = {"pdelta": "PDelta", "linear": "Linear"}
"""Columns' ``geometric_transformation`` settings -> OpenSees ``geomTransf`` types."""


@dataclasses.dataclass(frozen=True)
class FrameDesign:
    """What the inputs leave fixed (lengths m, stresses Pa). Materials as the RC column's
    `ColumnSection` (Ang et al. 1981 No. 3 and its PEER SPD entry); geometry and detailing are
    design assumptions (docs/frame.md)."""

    bay_width: float = 6.0
    beam_width: float = 0.30
    beam_depth: float = 0.55
    beam_bars: int = 3            # per face, top and bottom
    beam_bar_diameter: float = 0.020
    column_steel_ratio: float = 0.016  # A_s / A_g, 12 bars
    cover: float = 0.040          # clear, to the hoop
    hoop_diameter: float = 0.010
    hoop_spacing: float = 0.100
    transverse_steel_ratio: float = 0.012  # ρ_s, volumetric
    tension_strain: float = 0.001  # Concrete04 e_tu: tension stress decays to β f_t here
    tension_residual: float = 0.1  # Concrete04 β

    @classmethod
    def from_settings(cls, settings: dict | FrameDesign | None) -> FrameDesign:
        """A design from a mapping of field overrides (the structure source's ``section``)."""
        return column_model.from_settings(cls, settings, DESIGN, "frame design")

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    math.isfinite(value) and value > 0):
                raise ValueError(f"frame design {field.name} must be a finite number > 0, got {value!r}")
        if not isinstance(self.beam_bars, int):
            raise ValueError(f"frame design beam_bars must be a whole number of bars, got {self.beam_bars!r}")

    def column_section(self, column_depth: float) -> ColumnSection:
        """The column's square section with the materials of `ColumnSection`'s defaults."""
        bar_area = self.column_steel_ratio * column_depth**2 / 12
        return ColumnSection(width=column_depth, depth=column_depth, n_bars=12,
                             bar_diameter=math.sqrt(4 * bar_area / math.pi), hoop_diameter=self.hoop_diameter,
                             hoop_spacing=self.hoop_spacing, transverse_steel_ratio=self.transverse_steel_ratio,
                             cover=self.cover)

    @property
    def beam_confinement(self) -> ColumnSection:
        """The section Mander's model confines the beams' core by: a square of the beam's width
        with its hoops and bars (the narrow side sets the confinement of a rectangular core)."""
        return ColumnSection(width=self.beam_width, depth=self.beam_width, bar_diameter=self.beam_bar_diameter,
                             hoop_diameter=self.hoop_diameter, hoop_spacing=self.hoop_spacing,
                             transverse_steel_ratio=self.transverse_steel_ratio, cover=self.cover)

    @property
    def beam_bar_area(self) -> float:
        return math.pi * self.beam_bar_diameter**2 / 4

    @property
    def tensile_strength(self) -> float:
        """Modulus of rupture f_r = 0.62 sqrt(f'c [MPa]) MPa (ACI 318-19 eq. 19.2.3.1)."""
        return 0.62e6 * math.sqrt(column_model.SECTION.fc / 1e6)


DESIGN = FrameDesign()


def floor_nodes(floor: int) -> tuple[int, int]:
    """(left, right) node tags of floor 1..N_STOREYS (floor 0: the bases 1, 2)."""
    return (1, 2) if floor == 0 else (10 * floor + 1, 10 * floor + 2)


def plastic_hinge_length(shear_span: float, fy: float, bar_diameter: float) -> float:
    """Paulay & Priestley (1992): L_p = 0.08 L + 0.022 f_y[MPa] d_b (m), L the shear span."""
    return 0.08 * shear_span + 0.022 * (fy / 1e6) * bar_diameter


def regularised_crushing_strain(length: float, section: ColumnSection, bar_diameter: float) -> float:
    """ε_cu' = ε_cc + (ε_cu − ε_cc) L_p / w (as `_column_model.regularised_crushing_strain`): the
    end point of an element of ``length`` in double curvature (shear span L / 2), weight w."""
    _, eps_cc, eps_cu = mander_confined(section)
    weight = length / (N_INTEGRATION_POINTS * (N_INTEGRATION_POINTS - 1))
    return eps_cc + (eps_cu - eps_cc) * plastic_hinge_length(length / 2, section.fy, bar_diameter) / weight


def _materials(ops, tags: tuple[int, int, int], section: ColumnSection, length: float, bar_diameter: float,
               design: FrameDesign) -> None:
    core, cover, steel = tags
    fcc, eps_cc, _ = mander_confined(section)
    ec = section.concrete_modulus
    ft, etu, beta = design.tensile_strength, design.tension_strain, design.tension_residual
    ops.uniaxialMaterial("Concrete04", core, -fcc, -eps_cc, -regularised_crushing_strain(length, section, bar_diameter),
                         ec, ft, etu, beta)
    ops.uniaxialMaterial("Concrete04", cover, -section.fc, -section.eps_c0, -section.eps_spall, ec, ft, etu, beta)
    ops.uniaxialMaterial("Steel02", steel, section.fy, section.steel_modulus, section.hardening_ratio,
                         18.0, 0.925, 0.15)


def _rectangle(ops, tag: int, materials: tuple[int, int, int], width: float, depth: float, core_edge: float,
               bars: list[tuple[float, int, float]]) -> None:
    """Fibre section ``depth`` (local y) x ``width``: core inside ``core_edge`` of each face
    (the hoop's centre line), cover outside; ``bars`` (y, count, area of one bar)."""
    core, cover, steel = materials
    y_edge, z_edge = depth / 2, width / 2
    y_core, z_core = y_edge - core_edge, z_edge - core_edge
    ops.section("Fiber", tag)
    ops.patch("rect", core, CORE_FIBRES, 1, -y_core, -z_core, y_core, z_core)
    ops.patch("rect", cover, 2, 1, y_core, -z_edge, y_edge, z_edge)
    ops.patch("rect", cover, 2, 1, -y_edge, -z_edge, -y_core, z_edge)
    ops.patch("rect", cover, CORE_FIBRES, 1, -y_core, z_core, y_core, z_edge)
    ops.patch("rect", cover, CORE_FIBRES, 1, -y_core, -z_edge, y_core, -z_core)
    z_bar = z_core  # 2-D section: only the bars' y matters
    for y, count, area in bars:
        ops.layer("straight", steel, count, area, y, z_bar, y, -z_bar)


def column_bars(section: ColumnSection) -> list[tuple[float, int, float]]:
    """The column's bar layers (y m, count, bar area m²): 4 per face, 12 in all."""
    y_bar = section.depth / 2 - section.cover - section.hoop_diameter - section.bar_diameter / 2
    return [(y_bar, 4, section.bar_area), (-y_bar, 4, section.bar_area),
            (y_bar / 3, 2, section.bar_area), (-y_bar / 3, 2, section.bar_area)]


def beam_bars(design: FrameDesign) -> list[tuple[float, int, float]]:
    """The beam's bar layers (y m, count, bar area m²): top and bottom."""
    y_bar = design.beam_depth / 2 - design.cover - design.hoop_diameter - design.beam_bar_diameter / 2
    return [(y_bar, design.beam_bars, design.beam_bar_area), (-y_bar, design.beam_bars, design.beam_bar_area)]


def build(ops, storey_height: float, floor_mass: float, column_depth: float, design: FrameDesign = DESIGN,
          geometric_transformation: str = "pdelta", gravity: bool = True) -> None:
    """Wipe the domain, build the frame and (``gravity``) apply the floors' weight, held after.

    ``gravity=False`` leaves the frame unloaded (the independent checks of tests/test_frame.py
    compare it with an elastic matrix model).

    Raises:
        RuntimeError: when the gravity analysis does not converge.
    """
    ops.wipe()
    ops.model("basic", "-ndm", 2, "-ndf", 3)
    for floor in range(N_STOREYS + 1):
        left, right = floor_nodes(floor)
        ops.node(left, 0.0, floor * storey_height)
        ops.node(right, design.bay_width, floor * storey_height)
        if floor == 0:
            ops.fix(left, 1, 1, 1)
            ops.fix(right, 1, 1, 1)
        else:
            ops.mass(left, floor_mass / 2, 0.0, 0.0)
            ops.mass(right, floor_mass / 2, 0.0, 0.0)

    column = design.column_section(column_depth)
    _materials(ops, (1, 2, 3), column, storey_height, column.bar_diameter, design)
    _rectangle(ops, 1, (1, 2, 3), column.width, column.depth, design.cover + design.hoop_diameter / 2,
               column_bars(column))
    _materials(ops, (4, 5, 6), design.beam_confinement, design.bay_width, design.beam_bar_diameter, design)
    _rectangle(ops, 2, (4, 5, 6), design.beam_width, design.beam_depth, design.cover + design.hoop_diameter / 2,
               beam_bars(design))
    ops.geomTransf(TRANSFORMATIONS[geometric_transformation], 1)
    ops.geomTransf("Linear", 2)
    ops.beamIntegration("Lobatto", 1, 1, N_INTEGRATION_POINTS)
    ops.beamIntegration("Lobatto", 2, 2, N_INTEGRATION_POINTS)
    element = 0
    for floor in range(1, N_STOREYS + 1):
        for below, above in zip(floor_nodes(floor - 1), floor_nodes(floor)):
            element += 1
            ops.element("forceBeamColumn", element, below, above, 1, 1, "-iter", ELEMENT_ITERATIONS, ELEMENT_TOLERANCE)
    for floor in range(1, N_STOREYS + 1):
        element += 1
        ops.element("forceBeamColumn", element, *floor_nodes(floor), 2, 2, "-iter", ELEMENT_ITERATIONS,
                    ELEMENT_TOLERANCE)
    if not gravity:
        return
    ops.timeSeries("Linear", 1)
    ops.pattern("Plain", 1, 1)
    for floor in range(1, N_STOREYS + 1):
        for node in floor_nodes(floor):
            ops.load(node, 0.0, -floor_mass * G / 2, 0.0)
    ops.constraints("Plain")
    ops.numberer("RCM")
    ops.system("BandGeneral")
    ops.test("NormDispIncr", 1e-10, 50)
    ops.algorithm("Newton")
    ops.integrator("LoadControl", 1.0 / GRAVITY_STEPS)
    ops.analysis("Static")
    if ops.analyze(GRAVITY_STEPS) != 0:
        raise RuntimeError(f"gravity analysis did not converge (h={storey_height} m, m={floor_mass} kg, "
                           f"d={column_depth} m)")
    ops.loadConst("-time", 0.0)
    ops.wipeAnalysis()


def periods(ops, n_modes: int = N_STOREYS) -> np.ndarray:
    """Periods (s) of the first ``n_modes`` modes of the built model's current tangent."""
    eigenvalues = np.asarray(ops.eigen(n_modes), dtype=np.float64)
    return 2 * np.pi / np.sqrt(eigenvalues)


def floor_displacements(ops) -> np.ndarray:
    """[N_STOREYS] each floor's mean horizontal displacement (m)."""
    return np.array([sum(ops.nodeDisp(node, 1) for node in floor_nodes(floor)) / 2
                     for floor in range(1, N_STOREYS + 1)])


def max_storey_drift(floors: np.ndarray, storey_height: float) -> float:
    """max_k |u_k − u_{k−1}| / h of floor displacements [N_STOREYS] (u_0 = 0)."""
    return float(np.max(np.abs(np.diff(floors, prepend=0.0))) / storey_height)


def rayleigh_coefficients(omega1: float, omega2: float, zeta: float = DAMPING_RATIO) -> tuple[float, float]:
    """(a0, a1) with C = a0 M + a1 K_init, damping ζ at ω₁ and ω₂ (Chopra eq. 11.4.9)."""
    return 2 * zeta * omega1 * omega2 / (omega1 + omega2), 2 * zeta / (omega1 + omega2)


def damping_coefficients(ops) -> tuple[float, float]:
    """(a0, a1) of the built frame: `rayleigh_coefficients` at the ω of its first two modes
    (`periods`: the tangent after gravity)."""
    omega = 2 * np.pi / periods(ops, 2)
    return rayleigh_coefficients(omega[0], omega[1])


def collapse_reason(floors: np.ndarray, storey_height: float, collapse_drift: float) -> str:
    """Why floor displacements [N_STOREYS] (m) count as collapsed, `max_storey_drift` >
    ``collapse_drift``; "" when not."""
    drift = max_storey_drift(floors, storey_height)
    if drift > collapse_drift:
        return f"inter-storey drift {drift:.1%} > collapse limit {collapse_drift:.1%}"
    return ""


def properties(storey_height: float, floor_mass: float, column_depth: float, design: FrameDesign = DESIGN,
               geometric_transformation: str = "pdelta") -> np.ndarray:
    """Periods (s) of modes 1..3 after gravity (the tangent: P-Delta and the concrete under load)."""
    ops = import_opensees()
    build(ops, storey_height, floor_mass, column_depth, design, geometric_transformation)
    result = periods(ops)
    ops.wipe()
    return result


def transient(
    ops,
    ground_acceleration: np.ndarray,
    dt: float,
    storey_height: float,
    floor_mass: float,
    column_depth: float,
    *,
    time_limit_s: float,
    collapse_drift: float,
    tolerance: float = DEFAULT_TOLERANCE,
    substeps: int = SUBSTEPS,
    design: FrameDesign = DESIGN,
    geometric_transformation: str = "pdelta",
    gravity: bool = True,
) -> tuple[np.ndarray, str, str]:
    """Build, apply gravity, then integrate the floors' response to one horizontal record.

    Args:
        ops: the OpenSees module (`import_opensees`); `_opensees.transient` builds and integrates the frame in
            its global domain.
        ground_acceleration: [T] m/s², sample k at t = k·dt (linear between samples).
        dt: the record's step, s.
        storey_height: h, the height of every storey, m.
        floor_mass: each floor's mass, kg (lumped half at each of its two nodes, horizontal only).
        column_depth: the square columns' depth and width, m.
        time_limit_s: wall-clock limit of this analysis (the build included), s.
        collapse_drift: max |inter-storey drift| beyond which the analysis stops as "collapsed".
        tolerance: NormDispIncr tolerance, m.
        substeps: integration steps per record step (the excitation is linear in between).
        design: what the inputs leave fixed (`FrameDesign`).
        geometric_transformation: the columns' transformation, a key of `TRANSFORMATIONS`.
        gravity: apply the floors' weight first, as `build`.

    Returns:
        (floor displacements [T, N_STOREYS] m relative to the ground, row 0 = 0: whole when
        "ok"; up to and including the first step past the collapse drift when "collapsed", NaN
        after; all NaN when "failed" or "timeout"; status; reason, as the column's).
    """
    return driver.transient(
        ops, ground_acceleration, dt,
        build=functools.partial(build, storey_height=storey_height, floor_mass=floor_mass, column_depth=column_depth,
                                design=design, geometric_transformation=geometric_transformation, gravity=gravity),
        damping=damping_coefficients, numberer="RCM", read=floor_displacements,
        collapse=functools.partial(collapse_reason, storey_height=storey_height, collapse_drift=collapse_drift),
        time_limit_s=time_limit_s, tolerance=tolerance, substeps=substeps, response_shape=(N_STOREYS,))


def pushover(storey_height: float, floor_mass: float, column_depth: float, roof_drift: float = 0.04,
             increment: float = 0.0005, design: FrameDesign = DESIGN,
             geometric_transformation: str = "pdelta") -> tuple[np.ndarray, np.ndarray]:
    """Monotonic pushover under gravity, lateral loads ∝ floor number (inverted triangle, equal
    floor masses), displacement-controlled at the roof's left node.

    Returns:
        (roof drift u_roof / (3 h) [N], base shear N [N]).
    """
    ops = import_opensees()
    build(ops, storey_height, floor_mass, column_depth, design, geometric_transformation)
    ops.timeSeries("Linear", 3)
    ops.pattern("Plain", 3, 3)
    for floor in range(1, N_STOREYS + 1):
        for node in floor_nodes(floor):
            ops.load(node, floor / 2, 0.0, 0.0)
    ops.constraints("Plain")
    ops.numberer("RCM")
    ops.system("BandGeneral")
    ops.test("NormDispIncr", DEFAULT_TOLERANCE, 50)
    ops.algorithm("Newton")
    roof = floor_nodes(N_STOREYS)[0]
    height = N_STOREYS * storey_height
    du = increment * height
    ops.integrator("DisplacementControl", roof, 1, du)
    ops.analysis("Static")
    drifts, shears = [0.0], [0.0]
    for _ in range(math.ceil(roof_drift / increment)):
        if ops.analyze(1) != 0 and not any(ops.algorithm(*algorithm) or ops.analyze(1) == 0
                                           for algorithm in column_model.PUSHOVER_FALLBACK):
            break
        ops.algorithm("Newton")
        ops.reactions()
        drifts.append(ops.nodeDisp(roof, 1) / height)
        shears.append(-sum(ops.nodeReaction(node, 1) for node in floor_nodes(0)))
    ops.wipe()
    return np.asarray(drifts), np.asarray(shears)
