"""`mcgru column properties` (model vs Tables 8-10) and `mcgru column pushover` (cyclic plot)."""

from __future__ import annotations

import argparse
from pathlib import Path

import yaml

from mcgru.data.cases import SECTION_KEY, load_case, structure_config_path


def load_columns(path: str | Path | None = None) -> dict[str, list[dict]]:
    """{split: [{index, height_m, axial_ratio, paper_mass_kg, paper_stiffness_N_per_m,
    paper_frequency_Hz}, ...]} for splits train / val / test."""
    with open(path or structure_config_path("column")) as f:
        content = yaml.safe_load(f)
    content.pop(SECTION_KEY, None)
    return content


def model_options(path: str | Path | None = None) -> dict:
    """The column model's options of the datasets: the file's ``section`` and the case's
    ``geometric_transformation``."""
    with open(path or structure_config_path("column")) as f:
        section = yaml.safe_load(f).get(SECTION_KEY)
    transformation = load_case("column")["simulator"]["params"].get("geometric_transformation", "pdelta")
    return {"section": section, "geometric_transformation": transformation}


def properties_table(path: str | Path | None = None) -> list[dict]:
    """One row per column of Tables 8-10: the model's mass, stiffness, frequency beside the paper's."""
    from mcgru.simulate import column

    options = model_options(path)
    rows = []
    for split, columns in load_columns(path).items():
        for c in columns:
            mass, stiffness, frequency = column.properties(c["height_m"], c["axial_ratio"], **options)
            rows.append(dict(
                split=split, index=c["index"], height_m=c["height_m"], axial_ratio=c["axial_ratio"],
                mass_kg=mass, paper_mass_kg=c["paper_mass_kg"],
                stiffness_N_per_m=stiffness, paper_stiffness_N_per_m=c["paper_stiffness_N_per_m"],
                frequency_Hz=frequency, paper_frequency_Hz=c["paper_frequency_Hz"],
            ))
    return rows


def _percent(model: float, paper: float) -> str:
    return f"{100 * (model / paper - 1):+.1f}"


def format_table(rows: list[dict]) -> str:
    """Markdown table of `properties_table` rows (stiffness in kN/m, mass in t, as the paper)."""
    lines = [
        "| split | no. | H (mm) | n | mass (t) model / paper | k (kN/m) model / paper | Δk % "
        "| f (Hz) model / paper | Δf % |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['split']} | {r['index']} | {1000 * r['height_m']:.0f} | {r['axial_ratio']:g} "
            f"| {r['mass_kg'] / 1e3:.2f} / {r['paper_mass_kg'] / 1e3:.2f} "
            f"| {r['stiffness_N_per_m'] / 1e3:.3g} / {r['paper_stiffness_N_per_m'] / 1e3:.3g} "
            f"| {_percent(r['stiffness_N_per_m'], r['paper_stiffness_N_per_m'])} "
            f"| {r['frequency_Hz']:.2f} / {r['paper_frequency_Hz']:.2f} "
            f"| {_percent(r['frequency_Hz'], r['paper_frequency_Hz'])} |"
        )
    dk = max(abs(r["stiffness_N_per_m"] / r["paper_stiffness_N_per_m"] - 1) for r in rows)
    df = max(abs(r["frequency_Hz"] / r["paper_frequency_Hz"] - 1) for r in rows)
    lines.append("")
    lines.append(f"max |Δk| = {100 * dk:.1f} %, max |Δf| = {100 * df:.1f} % over {len(rows)} columns")
    return "\n".join(lines)


def _properties(args: argparse.Namespace) -> int:
    print(format_table(properties_table(args.config)))
    return 0


def plot_pushover(height: float, axial_ratio: float, out: str | Path) -> Path:
    """Cyclic pushover of one column, base shear (kN) against drift (%), written to ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mcgru.simulate import column

    drift, shear = column.cyclic_pushover(height, axial_ratio, **model_options())
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.plot(100 * drift, shear / 1e3, lw=1.0)
    ax.set_xlabel("drift u / H (%)")
    ax.set_ylabel("base shear (kN)")
    ax.set_title(f"Cyclic pushover, H = {1000 * height:.0f} mm, n = {axial_ratio:g}")
    ax.grid(True, alpha=0.4)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def _pushover(args: argparse.Namespace) -> int:
    print(plot_pushover(args.height, args.axial_ratio, args.out))
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser("column")
    commands = parser.add_subparsers(dest="column_command", required=True, metavar="COMMAND")

    props = commands.add_parser("properties", help="model mass / stiffness / frequency vs Tables 8-10")
    props.add_argument("--config", help="column table YAML (default: the shipped structures/column.yaml)")
    props.set_defaults(handler=_properties)

    push = commands.add_parser("pushover", help="cyclic pushover plot (base shear vs drift)")
    push.add_argument("--height", type=float, default=1.6, help="column height, m (default 1.6)")
    push.add_argument("--axial-ratio", type=float, default=0.38, help="P / (f'c A_g) (default 0.38)")
    push.add_argument("--out", required=True, help="output image, e.g. pushover.png")
    push.set_defaults(handler=_pushover)
