"""The one unit system used inside taichi-bone, and every conversion into it.

Inside the package: time in days, cell densities and molecular concentrations in pM, bone volume
fraction as a fraction in [0, 1], stiffness and strain energy density in GPa, forces in N, moments
in N·m, section coordinates in mm (converted to m inside the beam integrals). Conversions happen
at the boundary only, through the constants and functions of this module (docs/model.md §0, §1).
"""

AVOGADRO_PER_MOL = 6.02214076e23
#: 1 pM = 1e-12 mol/L = 1e-12 * N_A / 1e15 µm³ = 6.02214076e-4 cells per µm³ (docs/model.md §0, §13)
CELLS_PER_UM3_PER_PM = AVOGADRO_PER_MOL * 1e-12 / 1e15

DAYS_PER_YEAR = 365.0  # docs/model.md §1 [A]
MM_PER_M = 1e3
PA_PER_GPA = 1e9


def per_cell_rate_to_per_pM_day(rate_um3_per_cell_day: float) -> float:
    """Convert a per-cell volumetric rate (µm³ of bone per cell per day) into 1/(pM·day).

    ``kres = 9.43e3 µm³/day -> 5.67888 /(pM·day)``, ``kform = 150 -> 0.0903321`` (docs/model.md §0, §4).
    """
    return rate_um3_per_cell_day * CELLS_PER_UM3_PER_PM


def mm_to_m(x_mm):
    """Millimetres to metres."""
    return x_mm / MM_PER_M


def gpa_to_pa(x_gpa):
    """GPa to Pa."""
    return x_gpa * PA_PER_GPA


#: the package's short unit names, as UDUNITS (and so CF) spells them; names not listed are UDUNITS already
_UDUNITS = {"pM": "pmol/L", "pM/day": "pmol/L/day", "1/pM": "L/pmol", "1/(pM·day)": "L/pmol/day"}


def udunits(unit: str) -> str:
    """A unit as written in results files, which CF readers parse with UDUNITS: ``"pM"`` -> ``"pmol/L"``."""
    return _UDUNITS.get(unit, unit)
