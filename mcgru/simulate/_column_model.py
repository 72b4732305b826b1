"""OpenSees model of the Ang et al. (1981) No. 3 RC cantilever (paper Section 3.3) and its analyses.

Everything here runs inside one process's global OpenSees domain: call it from a worker process
(see `mcgru.simulate.column`), never from two threads. OpenSees is imported lazily by
`import_opensees`, so importing this module loads nothing; it, the retry ladder and the transient
integration are the OpenSees driver the frame shares (`mcgru.simulate._opensees`).

Model (units inside OpenSees: N, m, s, Pa):

* one force-based element (``forceBeamColumn``, 3 Gauss-Lobatto points) from the fixed base to the
  top node, ``PDelta`` transformation (``Linear`` for ablations); lumped mass m = P / g at the top
  (horizontal and vertical);
* 2-D fibre section, 400 x 400 mm: confined core inside the hoop centre line and unconfined cover
  (``Concrete04``, the Mander/Popovics curve with Karsan-Jirsa unloading, no tension; the core's
  crushing strain regularised to the plastic-hinge length, see `regularised_crushing_strain`),
  12 Φ16 bars (4 per face) in ``Steel02`` (Menegotto-Pinto);
* gravity P = n · f'c · A_g applied first (10 load steps), then uniform horizontal excitation with
  Rayleigh damping; Newmark average acceleration.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from mcgru.simulate import _opensees as driver
from mcgru.simulate._opensees import import_opensees
from mcgru.units import G


def from_settings(cls, settings, default, kind: str):
    """The dataclass ``cls`` from a mapping of field overrides (a structure source's YAML
    ``section``), ``settings`` itself when it is one, ``default`` when None; ValueError naming
    the unknown fields (``kind`` in the message) and the valid ones."""
    if settings is None:
        return default
    if isinstance(settings, cls):
        return settings
    names = [field.name for field in dataclasses.fields(cls)]
    unknown = sorted(set(settings) - set(names))
    if unknown:
        raise ValueError(f"unknown {kind} setting(s) {', '.join(unknown)}; valid: {', '.join(names)}")
    return cls(**settings)


@dataclasses.dataclass(frozen=True)
class ColumnSection:
    """Ang et al. (1981) No. 3 (paper Section 3.3); lengths m, stresses Pa.

    Confinement from the source the paper cites, the PEER Structural Performance Database entry
    of the specimen: volumetric transverse steel ratio ρ_s = ``transverse_steel_ratio`` = 0.028
    and hoop yield stress ``hoop_yield`` = 320 MPa (the Φ12 @ 100 mm perimeter hoop alone would
    give ρ_s ≈ 0.013; the rest comes from the inner hoop of the specimen). Mander's rectangular
    model takes ρ_s / 2 in each direction, every bar laterally restrained (the arching clear
    spacings w' run between adjacent bars). Not given by either source, assumed: ``cover``
    (clear, to the hoop) 20 mm. `configs/structures/column.yaml` (``section``) sets these fields
    for the datasets; the defaults here are the same values.
    """

    width: float = 0.400
    depth: float = 0.400
    n_bars: int = 12  # 4 per face: corners + 2 intermediate
    bar_diameter: float = 0.016
    hoop_diameter: float = 0.012
    hoop_spacing: float = 0.100
    transverse_steel_ratio: float = 0.028  # ρ_s, volumetric (PEER SPD)
    cover: float = 0.020
    fy: float = 427e6
    fu: float = 670e6
    steel_modulus: float = 200e9
    steel_uniform_strain: float = 0.10  # strain at fu, for the Steel02 hardening ratio
    hoop_yield: float = 320e6  # PEER SPD
    fc: float = 23.6e6  # f'c (unconfined cylinder strength)
    eps_c0: float = 0.002  # strain at f'c (unconfined)
    eps_spall: float = 0.005  # unconfined cover crushes (stress -> 0) beyond this strain

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    math.isfinite(value) and value > 0):
                raise ValueError(f"section.{field.name} must be a finite number > 0, got {value!r}")
        if self.transverse_steel_ratio >= 0.1:
            raise ValueError("section.transverse_steel_ratio is the volumetric ratio ρ_s (e.g. "
                             f"0.028), got {self.transverse_steel_ratio!r}")

    @classmethod
    def from_settings(cls, settings: "dict | ColumnSection | None") -> "ColumnSection":
        """A section from a mapping of field overrides (e.g. the YAML ``section``), or as given.

        Raises:
            ValueError: an unknown field (listing the valid ones) or a value that is not > 0.
        """
        return from_settings(cls, settings, SECTION, "section")

    @property
    def gross_area(self) -> float:
        return self.width * self.depth

    @property
    def bar_area(self) -> float:
        return math.pi * self.bar_diameter**2 / 4

    @property
    def concrete_modulus(self) -> float:
        """Mander et al. (1988): Ec = 5000 sqrt(f'c [MPa]) MPa."""
        return 5000e6 * math.sqrt(self.fc / 1e6)

    @property
    def hardening_ratio(self) -> float:
        """Steel02 b = (fu - fy) / (Es (eps_u - eps_y)), the bilinear fit from yield to fu."""
        eps_y = self.fy / self.steel_modulus
        return (self.fu - self.fy) / (self.steel_modulus * (self.steel_uniform_strain - eps_y))


def mander_confined(section: ColumnSection) -> tuple[float, float, float]:
    """Confined-core strength and strains by Mander, Priestley & Park (1988), rectangular hoops.

    Effective lateral pressure f_l = k_e ρ f_yh with the arching factor
    k_e = (1 - Σ w'² / (6 b_c d_c)) (1 - s' / 2b_c) (1 - s' / 2d_c) / (1 - ρ_cc);
    f'cc = f'c (-1.254 + 2.254 sqrt(1 + 7.94 f_l / f'c) - 2 f_l / f'c) (equal pressure both ways);
    ε_cc = ε_c0 (1 + 5 (f'cc / f'c - 1)); ultimate ε_cu = 0.004 + 1.4 ρ_s f_yh ε_su / f'cc
    (Priestley et al. 1996).

    Returns:
        (f'cc Pa, ε_cc, ε_cu), positive numbers.
    """
    s = section
    core = s.width - 2 * s.cover - s.hoop_diameter  # hoop centre line to centre line
    bar_pitch = (s.width - 2 * (s.cover + s.hoop_diameter) - s.bar_diameter) / 3
    clear_bar_spacing = bar_pitch - s.bar_diameter  # w', 3 per face, 4 faces
    clear_hoop_spacing = s.hoop_spacing - s.hoop_diameter  # s'
    rho_cc = s.n_bars * s.bar_area / core**2
    k_e = (
        (1 - 12 * clear_bar_spacing**2 / (6 * core * core))
        * (1 - clear_hoop_spacing / (2 * core)) ** 2
        / (1 - rho_cc)
    )
    rho_one_way = s.transverse_steel_ratio / 2
    pressure = k_e * rho_one_way * s.hoop_yield / s.fc
    fcc = s.fc * (-1.254 + 2.254 * math.sqrt(1 + 7.94 * pressure) - 2 * pressure)
    eps_cc = s.eps_c0 * (1 + 5 * (fcc / s.fc - 1))
    eps_cu = 0.004 + 1.4 * s.transverse_steel_ratio * s.hoop_yield * s.steel_uniform_strain / fcc
    return fcc, eps_cc, eps_cu


SECTION = ColumnSection()
TOP = 2  # node tag of the column top
N_INTEGRATION_POINTS = 3
"""Gauss-Lobatto points of the force-based element. With 3, the base point's weight is H/6
(0.13-0.35 m for H = 0.8-2.1 m), of the order of the Paulay-Priestley plastic-hinge length
(0.21-0.32 m); 5 points (base weight H/20) crush the core at ~2.5 % drift in the cyclic
pushover instead of degrading gradually. The remaining mismatch is regularised in the material
(`regularised_crushing_strain`)."""
TRANSFORMATIONS = {"pdelta": "PDelta", "linear": "Linear"}
"""``geometric_transformation`` settings -> OpenSees ``geomTransf`` types; ``pdelta`` (the
default) includes the P-Delta moment of the gravity load, ``linear`` leaves it out (ablations)."""


def plastic_hinge_length(height: float, section: ColumnSection = SECTION) -> float:
    """Paulay & Priestley (1992): L_p = 0.08 H + 0.022 f_y[MPa] d_b (m)."""
    return 0.08 * height + 0.022 * (section.fy / 1e6) * section.bar_diameter


def base_integration_weight(height: float) -> float:
    """Weight of the base point of `N_INTEGRATION_POINTS`-point Gauss-Lobatto: H / (N (N - 1))."""
    return height / (N_INTEGRATION_POINTS * (N_INTEGRATION_POINTS - 1))


def regularised_crushing_strain(height: float, section: ColumnSection = SECTION) -> float:
    """Core crushing strain scaled so that the base point's plastic rotation matches the hinge's.

    A force-based element localises softening at its base point, whose length is the
    integration weight w (H / 6), not the physical plastic-hinge length L_p: the drift capacity
    follows w·(ε_cu − ε_cc) rather than L_p·(ε_cu − ε_cc). Scaling the post-peak strain range,
    ε_cu' = ε_cc + (ε_cu − ε_cc) L_p / w, restores it (the plastic-hinge form of the
    regularisation of Coleman & Spacone 2001). L_p / w is 1.6 for H = 0.8 m, 1.0 near
    H = 1.35 m and 0.9 for H = 2.1 m.
    """
    _, eps_cc, eps_cu = mander_confined(section)
    return eps_cc + (eps_cu - eps_cc) * plastic_hinge_length(height, section) / base_integration_weight(height)
ELEMENT_ITERATIONS, ELEMENT_TOLERANCE = 50, 1e-12
"""Iterations and tolerance of the force-based element's own state determination (OpenSees'
defaults are 10 and 1e-12; 10 are not always enough once the core crushes at the base)."""
CORE_FIBRES = 20  # fibre layers through the depth of the core (2-D section: depth only)
GRAVITY_STEPS = 10


def axial_load(axial_ratio: float, section: ColumnSection = SECTION) -> float:
    """P = n · f'c · A_g (N)."""
    return axial_ratio * section.fc * section.gross_area


def column_mass(axial_ratio: float, section: ColumnSection = SECTION) -> float:
    """The top mass m = P / g (kg)."""
    return axial_load(axial_ratio, section) / G


def build(ops, height: float, axial_ratio: float, section: ColumnSection = SECTION,
          geometric_transformation: str = "pdelta") -> float:
    """Wipe the domain, build the cantilever and apply the gravity load (held constant after).

    Args:
        ops: the OpenSees module (`import_opensees`), whose global domain is wiped and rebuilt.
        height: H, from the fixed base to the top node, m.
        axial_ratio: n = P / (f'c · A_g), the axial load ratio of the gravity load P.
        section: the fibre section's geometry and materials (`ColumnSection`).
        geometric_transformation: a key of `TRANSFORMATIONS`.

    Returns:
        The top mass (kg).

    Raises:
        RuntimeError: when the gravity analysis does not converge.
    """
    s = section
    mass = column_mass(axial_ratio, s)
    ops.wipe()
    ops.model("basic", "-ndm", 2, "-ndf", 3)
    ops.node(1, 0.0, 0.0)
    ops.node(TOP, 0.0, height)
    ops.fix(1, 1, 1, 1)
    ops.mass(TOP, mass, mass, 0.0)

    core, cover, steel = 1, 2, 3
    fcc, eps_cc, _ = mander_confined(s)
    eps_cu = regularised_crushing_strain(height, s)
    ec = s.concrete_modulus
    ops.uniaxialMaterial("Concrete04", core, -fcc, -eps_cc, -eps_cu, ec)
    ops.uniaxialMaterial("Concrete04", cover, -s.fc, -s.eps_c0, -s.eps_spall, ec)
    ops.uniaxialMaterial("Steel02", steel, s.fy, s.steel_modulus, s.hardening_ratio, 18.0, 0.925, 0.15)

    y_edge, z_edge = s.depth / 2, s.width / 2
    y_core = y_edge - s.cover - s.hoop_diameter / 2
    z_core = z_edge - s.cover - s.hoop_diameter / 2
    ops.section("Fiber", 1)
    ops.patch("rect", core, CORE_FIBRES, 1, -y_core, -z_core, y_core, z_core)
    ops.patch("rect", cover, 2, 1, y_core, -z_edge, y_edge, z_edge)  # top and bottom cover
    ops.patch("rect", cover, 2, 1, -y_edge, -z_edge, -y_core, z_edge)
    ops.patch("rect", cover, CORE_FIBRES, 1, -y_core, z_core, y_core, z_edge)  # side cover
    ops.patch("rect", cover, CORE_FIBRES, 1, -y_core, -z_edge, y_core, -z_core)
    y_bar = y_edge - s.cover - s.hoop_diameter - s.bar_diameter / 2
    z_bar = z_edge - s.cover - s.hoop_diameter - s.bar_diameter / 2
    for y, n in ((y_bar, 4), (-y_bar, 4), (y_bar / 3, 2), (-y_bar / 3, 2)):
        ops.layer("straight", steel, n, s.bar_area, y, z_bar, y, -z_bar)

    ops.geomTransf(TRANSFORMATIONS[geometric_transformation], 1)
    ops.beamIntegration("Lobatto", 1, 1, N_INTEGRATION_POINTS)
    ops.element("forceBeamColumn", 1, 1, TOP, 1, 1, "-iter", ELEMENT_ITERATIONS, ELEMENT_TOLERANCE)

    ops.timeSeries("Linear", 1)
    ops.pattern("Plain", 1, 1)
    ops.load(TOP, 0.0, -axial_load(axial_ratio, s), 0.0)
    ops.constraints("Plain")
    ops.numberer("Plain")
    ops.system("BandGeneral")
    ops.test("NormDispIncr", 1e-10, 50)
    ops.algorithm("Newton")
    ops.integrator("LoadControl", 1.0 / GRAVITY_STEPS)
    ops.analysis("Static")
    if ops.analyze(GRAVITY_STEPS) != 0:
        raise RuntimeError(f"gravity analysis did not converge (H={height} m, n={axial_ratio})")
    ops.loadConst("-time", 0.0)
    ops.wipeAnalysis()
    return mass


def tangent_lateral_stiffness(ops, mass: float) -> float:
    """Initial lateral stiffness (N/m) of the built model: k = m ω₁², rotation free (condensed).

    ω₁² is the first eigenvalue of the tangent stiffness after gravity (P-Delta and the concrete's
    tangent under the axial stress included) with the lumped top mass; with one lateral mass this
    is the lateral stiffness with the top rotation condensed out. Nothing is committed.
    """
    return mass * ops.eigen(1)[0]


def properties(height: float, axial_ratio: float, section: ColumnSection = SECTION,
               geometric_transformation: str = "pdelta") -> tuple[float, float, float]:
    """(mass kg, initial lateral stiffness N/m, natural frequency Hz) after gravity."""
    ops = import_opensees()
    mass = build(ops, height, axial_ratio, section, geometric_transformation)
    stiffness = tangent_lateral_stiffness(ops, mass)
    ops.wipe()
    return mass, stiffness, math.sqrt(stiffness / mass) / (2 * math.pi)


# --- transient analysis ------------------------------------------------------------------------

DAMPING_RATIO = 0.05
DAMPING_SECOND_FREQUENCY = 5.0
"""Rayleigh damping is anchored at ω₁ and this multiple of ω₁ (both at `DAMPING_RATIO`)."""

SUBSTEPS = 2
"""Newmark steps per record step: dt = 0.02 s / 2 keeps the period error of the stiffest column
(10.4 Hz) near 1 % (average acceleration: ΔT/T ≈ (π²/12)(Δt/T)², Chopra 2012 Fig. 5.5.2)."""

DEFAULT_TOLERANCE = 1e-8
"""NormDispIncr tolerance of the transient Newton iterations, m."""


def rayleigh_coefficients(omega1: float, zeta: float = DAMPING_RATIO) -> tuple[float, float]:
    """(a0, a1) with C = a0 M + a1 K_init, damping ζ at ω₁ and at 5 ω₁ (Chopra eq. 11.4.9)."""
    omega2 = DAMPING_SECOND_FREQUENCY * omega1
    return 2 * zeta * omega1 * omega2 / (omega1 + omega2), 2 * zeta / (omega1 + omega2)


def damping_coefficients(ops, axial_ratio: float, section: ColumnSection = SECTION) -> tuple[float, float]:
    """(a0, a1) of the built column: `rayleigh_coefficients` at ω₁ = sqrt(k / m) of its tangent
    lateral stiffness after gravity (`tangent_lateral_stiffness`)."""
    mass = column_mass(axial_ratio, section)
    return rayleigh_coefficients(math.sqrt(tangent_lateral_stiffness(ops, mass) / mass))


def top_displacement(ops) -> float:
    """The top's horizontal displacement relative to the base (m)."""
    return ops.nodeDisp(TOP, 1)


def collapse_reason(u: float, height: float, collapse_drift: float) -> str:
    """Why a top displacement ``u`` (m) counts as collapsed, |u| > ``collapse_drift`` · H; "" when not."""
    if abs(u) > collapse_drift * height:
        return f"drift {abs(u) / height:.1%} > collapse limit {collapse_drift:.1%}"
    return ""


def transient(
    ops,
    ground_acceleration: np.ndarray,
    dt: float,
    height: float,
    axial_ratio: float,
    *,
    time_limit_s: float,
    collapse_drift: float,
    tolerance: float = DEFAULT_TOLERANCE,
    substeps: int = SUBSTEPS,
    section: ColumnSection = SECTION,
    geometric_transformation: str = "pdelta",
) -> tuple[np.ndarray, str, str]:
    """Build, apply gravity, then integrate the top's response to one horizontal record.

    Args:
        ops: the OpenSees module (`import_opensees`); the model is built in its global domain.
        ground_acceleration: [T] m/s², sample k at t = k·dt (linear between samples).
        dt: the record's step, s.
        height: H, m (see `build`).
        axial_ratio: n (see `build`).
        time_limit_s: wall-clock limit of this analysis, s.
        collapse_drift: |u| / H beyond which the analysis stops as "collapsed".
        tolerance: NormDispIncr tolerance, m.
        substeps: integration steps per record step (the excitation is linear in between).
        section: the model's section (see `build`).
        geometric_transformation: the model's transformation, a key of `TRANSFORMATIONS` (see `build`).

    Returns:
        (displacement [T] m relative to the base, x[0] = 0: the whole history when "ok"; up to
        and including the first step past the collapse drift when "collapsed", NaN after; all
        NaN when "failed" or "timeout" (no trustworthy prefix);
        status "ok" | "collapsed" | "failed" | "timeout", reason: why it is not ok, or for an ok
        analysis how many steps the retry ladder rescued, "" when none).
    """
    return driver.transient(
        ops, ground_acceleration, dt,
        build=functools.partial(build, height=height, axial_ratio=axial_ratio, section=section,
                                geometric_transformation=geometric_transformation),
        damping=functools.partial(damping_coefficients, axial_ratio=axial_ratio, section=section),
        numberer="Plain", read=top_displacement,
        collapse=functools.partial(collapse_reason, height=height, collapse_drift=collapse_drift),
        time_limit_s=time_limit_s, tolerance=tolerance, substeps=substeps)


# --- cyclic pushover ---------------------------------------------------------------------------

PUSHOVER_FALLBACK = (("NewtonLineSearch", "-type", "Bisection"), ("KrylovNewton",), ("ModifiedNewton", "-initial"))
PUSHOVER_SUBSTEPS = 10
"""A pushover step that no algorithm of `PUSHOVER_FALLBACK` completes is retried in this many
sub-increments (crushing of the core at the section's edge can need them)."""


def _pushover_fallback(ops, du: float) -> bool:
    """Complete one displacement increment ``du`` (m) that Newton failed; True when done."""
    done = False
    for algorithm in PUSHOVER_FALLBACK:
        ops.algorithm(*algorithm)
        if ops.analyze(1) == 0:
            done = True
            break
    if not done:
        ops.integrator("DisplacementControl", TOP, 1, du / PUSHOVER_SUBSTEPS)
        done = True
        for _ in range(PUSHOVER_SUBSTEPS):
            if not any(ops.algorithm(*algorithm) or ops.analyze(1) == 0
                       for algorithm in (("Newton",), *PUSHOVER_FALLBACK)):
                done = False
                break
        ops.integrator("DisplacementControl", TOP, 1, du)
    ops.algorithm("Newton")
    return done


def cyclic_pushover(
    height: float, axial_ratio: float, drift_amplitudes=(0.0025, 0.005, 0.01, 0.015, 0.02, 0.03, 0.04),
    cycles: int = 2, drift_increment: float = 0.0005, section: ColumnSection = SECTION,
    geometric_transformation: str = "pdelta",
) -> tuple[np.ndarray, np.ndarray]:
    """Quasi-static displacement-controlled cycles at the top under constant gravity.

    Args:
        height: H, m (see `build`).
        axial_ratio: n (see `build`).
        section: the model's section (see `build`).
        geometric_transformation: the model's transformation, a key of `TRANSFORMATIONS` (see `build`).
        drift_amplitudes: peak drift ratios u/H, each run ``cycles`` times (+ then -).
        cycles: full cycles (+ then -) at each amplitude.
        drift_increment: drift per step.

    Returns:
        (drift ratio [N], base shear N [N]) with base shear = -horizontal base reaction.
    """
    ops = import_opensees()
    build(ops, height, axial_ratio, section, geometric_transformation)
    ops.timeSeries("Linear", 3)
    ops.pattern("Plain", 3, 3)
    ops.load(TOP, 1.0, 0.0, 0.0)
    ops.constraints("Plain")
    ops.numberer("Plain")
    ops.system("BandGeneral")
    ops.test("NormDispIncr", DEFAULT_TOLERANCE, 50)
    ops.algorithm("Newton")
    targets = [sign * a for a in drift_amplitudes for _ in range(cycles) for sign in (1, -1)] + [0.0]
    drifts, shears = [0.0], [0.0]
    for target in targets:
        start = ops.nodeDisp(TOP, 1) / height
        n = max(1, math.ceil(abs(target - start) / drift_increment))
        du = (target - start) * height / n
        ops.integrator("DisplacementControl", TOP, 1, du)
        ops.analysis("Static")
        for _ in range(n):
            if ops.analyze(1) != 0 and not _pushover_fallback(ops, du):
                raise RuntimeError(f"cyclic pushover did not converge at drift {drifts[-1]:.2%}")
            ops.reactions()
            drifts.append(ops.nodeDisp(TOP, 1) / height)
            shears.append(-ops.nodeReaction(1, 1))
    ops.wipe()
    return np.asarray(drifts), np.asarray(shears)
