"""Physical constants shared by the package. Public API units are SI: m, s, kg, N, m/s²."""

G = 9.80665
"""Standard gravity, m/s² (PGAs are given in g and converted with this)."""

DISPLAY = {"m": (1e3, "mm"), "m²": (1e6, "mm²")}
"""SI unit -> (factor, unit) in which tables, figures and progress lines show it."""


def display(unit: str) -> tuple[float, str]:
    """(factor, unit) to show a value of ``unit``: metres as millimetres, others as they are."""
    return DISPLAY.get(unit, (1.0, unit))


def common_unit(units) -> str:
    """The one unit of several quantities (e.g. every response of a simulator), or "mixed"."""
    distinct = set(units)
    return distinct.pop() if len(distinct) == 1 else "mixed"


def squared(unit: str) -> str:
    """The unit of a mean squared error of ``unit``: ``"m"`` -> ``"m²"``."""
    if unit == "mixed":
        return unit
    return f"{unit}²" if unit.isalpha() else f"({unit})²"


DIMENSIONLESS = ("", "1", "-")
"""The units of a dimensionless quantity: a simulator declares "1", `mcgru.evaluation.metrics.UNITS`
writes "1", a table "-"."""


def with_unit(text: str, unit: str) -> str:
    """``height = 1.6 m``: ``text`` followed by its unit, none for a dimensionless quantity
    (``axial_ratio = 0.38``)."""
    return text if unit in DIMENSIONLESS else f"{text} {unit}"


def heading(name: str, unit: str) -> str:
    """``MAE (mm)``, ``R² (-)``: a table column's heading, its unit in parentheses ("-" for a
    dimensionless quantity)."""
    return f"{name} ({'-' if unit in DIMENSIONLESS else unit})"


_PREFIXED = ("N", "Pa", "J", "W")
"""Units shown with k, M, G prefixes (force-based SI units: N, N/m, N·m, Pa, ...)."""


def format_value(value: float, unit: str) -> str:
    """A value and its unit as people read them: ``90 kN/m``, ``2.5 MN/m``, ``31.6 t`` (kg from
    1000 on), ``1.6 m``; 4 significant digits."""
    value = float(value)
    if unit == "kg" and abs(value) >= 1e3:
        return f"{value / 1e3:.4g} t"
    if unit.startswith(_PREFIXED):
        for factor, prefix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
            if abs(value) >= factor:
                return f"{value / factor:.4g} {prefix}{unit}"
    return with_unit(f"{value:.4g}", unit)
