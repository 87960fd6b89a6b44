"""The paper's figures, drawn from data (Lerebours et al. 2016, Figs. 4-10).

Each function takes plain arrays (or a result file, through the small extraction helpers), a caption that
names the scenario, the preset and the parameters, and a PNG path; it writes the figure headless (Agg,
no pyplot) and returns the path. The caption is stored in the PNG metadata and, through
:func:`write_index`, in ``figures.md``. The numbering follows the paper:

* :func:`fig4` turnover χ_BV(fbm) and OCu(fbm), OBu(fbm) (paper Fig. 4 a, b; optional c: C_1111(fbm));
* :func:`fig5` the initial fbm map, neutral axis, NC and the two study lines (paper Fig. 5c);
* :func:`fig6` total bone area against time: osteoporosis runs (a) and spaceflight/reloading runs (b);
* :func:`fig7` maps: fbm changes and fbm after a scenario (paper Fig. 7 a-c), or any maps;
* :func:`fig8` profiles along y and z through the NC at several times, one row per quantity
  (fbm, μ micro, μ tissue, turnover; paper Fig. 8 a-d);
* :func:`fig9` fbm profiles along y and z, initial and after 40 years, for several runs (paper Fig. 9);
* :func:`fig10` fbm of one RVE against time for several mechanics steps Δt (paper Appendix, Fig. 10);
* :func:`lambda_study` the reloading gain against λ (paper §3, spaceflight calibration of λ);
* :func:`bmd` what a clinic measures against time: the section's vBMD, aBMD and bone area, and the bone area of
  the cortical thirds (runs with the mineral option, docs/mineralisation.md);
* :func:`treatment` a treated run: each drug's serum concentration, the bone area (and BMD) against time, and the
  map of the change of fbm (docs/treatments.md §6).

Bone area curves are shown as the relative change ``A(t)/A(0) - 1`` in percent, as in the paper's Fig. 6.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import BadInput
from .maps import draw_map, limits_from_data, new_figure, nice_limit, save_figure
from .section import Section
from .stimulus import COUPLED
from .units import DAYS_PER_YEAR

__all__ = [
    "Profile",
    "area_curves_from_result",
    "bmd",
    "bmd_series_from_result",
    "fig4",
    "fig5",
    "fig6",
    "fig7",
    "fig8",
    "fig9",
    "fig10",
    "lambda_study",
    "nc_index", "profiles_from_result",
    "rve_series_from_result",
    "serum_series_names",
    "treatment",
    "treatment_from_result",
    "treatment_series_from_result",
    "write_index",
]


LABELS = {"fbm": "f_bm (-)", "mu": "μ (-)", **{f"mu_{kind.name}": f"μ, {kind.name} SED (-)" for kind in COUPLED},
          "chi_per_day": "turnover χ_BV (1/day)", "fbm_change": "Δf_bm (-)"}


@dataclass(frozen=True)
class Profile:
    """Values along the y and z axes through the NC (coordinates relative to the NC, mm)."""

    y_mm: np.ndarray
    along_y: np.ndarray
    z_mm: np.ndarray
    along_z: np.ndarray


def _curve(xy) -> tuple[np.ndarray, np.ndarray]:
    x, y = (np.asarray(a, dtype=np.float64) for a in xy)
    if x.shape != y.shape or x.ndim != 1:
        raise BadInput(f"a curve must be two 1-D arrays of equal length, got shapes {x.shape} and {y.shape}")
    return x, y


def _relative_percent(area) -> np.ndarray:
    a = np.asarray(area, dtype=np.float64)
    if not (np.isfinite(a[0]) and a[0] > 0):
        raise BadInput("a bone area curve must start with a positive area; pass areas in mm², not changes")
    return 100.0 * (a / a[0] - 1.0)


def _column(table: Mapping, *names):
    for n in names:
        if n in table:
            return np.asarray(table[n], dtype=np.float64)
    return None


# ---------------------------------------------------------------------------------------------- Fig. 4
def _fbm_panel(ax, ylabel: str, tag: str, sci: bool = False) -> None:
    """Axes of a Fig. 4 panel: fbm from 0 to 1 on x, ``ylabel`` on y, the panel tag and a legend."""
    ax.set_xlabel("bone volume fraction f_bm (-)")
    ax.set_ylabel(ylabel)
    ax.set_title(tag, loc="left")
    ax.set_xlim(0, 1)
    if sci:
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 3))
    ax.legend(fontsize=8)


def fig4(table: Mapping, path, caption: str = "", points: Mapping[str, Sequence] | None = None) -> Path:
    """Turnover χ_BV(fbm) (a), OCu(fbm) and OBu(fbm) (b), and C_1111(fbm) (c) when the table has it.

    Args:
        table: columns ``fbm`` and ``chi_per_day``, ``OCu_pM``, ``OBu_pM`` (any present), optionally
            ``C1111_GPa`` (and ``C1122_GPa``, ``C1133_GPa``); NaN entries are skipped.
        path: PNG to write.
        caption: names the preset and parameters.
        points: data marks for panel (a), ``{"fbm": [...], "chi_per_day": [...]}`` (e.g. Parfitt's turnover).
    """
    f = _column(table, "fbm")
    if f is None:
        raise BadInput("the fig4 table needs an 'fbm' column")
    chi = _column(table, "chi_per_day", "chi")
    ocu, obu = _column(table, "OCu_pM", "OCu"), _column(table, "OBu_pM", "OBu")
    stiff = [(n, _column(table, n)) for n in ("C1111_GPa", "C1122_GPa", "C1133_GPa") if n in table]
    n_panels = 2 + (1 if stiff else 0)
    fig = new_figure(figsize=(4.2 * n_panels, 3.8))
    axs = fig.subplots(1, n_panels)
    ax = axs[0]
    if chi is not None:
        ax.plot(f, chi, color="k", lw=1.5, label="χ_BV(f_bm)")
    if points:
        ax.plot(points["fbm"], points["chi_per_day"], "o", color="0.55", ms=6, label="data")
    _fbm_panel(ax, "turnover rate χ_BV (1/day)", "(a)", sci=True)
    ax = axs[1]
    for col, lab, c in ((ocu, "OCu", "C3"), (obu, "OBu", "C0")):
        if col is not None:
            ax.plot(f, col, color=c, lw=1.5, label=lab)
    _fbm_panel(ax, "uncommitted cell density (pM)", "(b)", sci=True)
    if stiff:
        ax = axs[2]
        for n, col in stiff:
            ax.plot(f, col, lw=1.5, label=n.replace("_GPa", ""))
        _fbm_panel(ax, "tissue stiffness (GPa)", "(c)")
    return save_figure(fig, path, caption)


# ---------------------------------------------------------------------------------------------- Fig. 5
def fig5(section: Section, path, caption: str = "", eps_xx=None, nc_mm=None, half_length_mm: float = 10.0
         ) -> Path:
    """Initial fbm map with the neutral axis (dashed), the NC (+) and the study lines along y and z (grey).

    Args:
        section: the initial section.
        eps_xx: (ny, nz) or (n,) axial strain under normal loads (its zero line is the neutral axis).
        nc_mm: (y, z) of the NC (mm); the study lines run ``half_length_mm`` either side of it.
    """
    fig = new_figure(figsize=(5.8, 4.8))
    ax = fig.add_subplot()
    draw_map(ax, section, section.fbm, name="fbm", eps_xx=eps_xx, nc_mm=nc_mm)
    if nc_mm is not None:
        y0, z0 = nc_mm
        h = half_length_mm
        ax.plot([z0, z0], [y0 - h, y0 + h], color="0.5", lw=2, alpha=0.8)
        ax.plot([z0 - h, z0 + h], [y0, y0], color="0.5", lw=2, alpha=0.8)
    ax.set_title("initial bone volume fraction", fontsize=10)
    return save_figure(fig, path, caption)


# ---------------------------------------------------------------------------------------------- Fig. 6
def _area_panel(ax, curves: Mapping[str, tuple], title: str, target_percent_per_year: float | None = None,
                years: bool = True) -> None:
    for label, xy in curves.items():
        t, a = _curve(xy)
        x = t / DAYS_PER_YEAR if years else t
        ax.plot(x, _relative_percent(a), lw=1.5, label=label, marker="." if t.size < 40 else None)
    if target_percent_per_year is not None and curves:
        t_end = max(_curve(xy)[0].max() for xy in curves.values())
        x = np.array([0.0, t_end / DAYS_PER_YEAR])
        ax.plot(x if years else x * DAYS_PER_YEAR, -target_percent_per_year * x, "k:", lw=1,
                label=f"-{target_percent_per_year:g} %/yr")
    ax.axhline(0.0, color="0.8", lw=0.8)
    ax.set_xlabel("time (years)" if years else "time (days)")
    ax.set_ylabel("total bone area change (%)")
    ax.set_title(title, loc="left", fontsize=10)
    ax.legend(fontsize=8)


def fig6(osteoporosis: Mapping[str, tuple], path, caption: str = "", spaceflight: Mapping[str, tuple] | None = None,
         target_percent_per_year: float | None = 1.0, spaceflight_target_percent: float | None = -1.8,
         spaceflight_target_day: float = 182.5) -> Path:
    """Total bone area against time (paper Fig. 6).

    Args:
        osteoporosis: ``{label: (t_day (T,), bone_area_mm2 (T,))}`` for panel (a), e.g. ``none``,
            ``micro``, ``tissue`` or a PTH calibration sweep.
        spaceflight: the same for panel (b) (disuse then reloading, e.g. a κ or λ sweep); omitted: one panel.
        target_percent_per_year: the osteoporosis target line (1 %/yr), None for none.
        spaceflight_target_percent, spaceflight_target_day: the spaceflight target mark (-1.8 % at 6 months).
    """
    n = 2 if spaceflight else 1
    fig = new_figure(figsize=(5.0 * n, 3.9))
    axs = np.atleast_1d(fig.subplots(1, n))
    _area_panel(axs[0], osteoporosis, "(a) osteoporosis", target_percent_per_year)
    if spaceflight:
        _area_panel(axs[1], spaceflight, "(b) spaceflight and reloading", None, years=False)
        if spaceflight_target_percent is not None:
            axs[1].plot([spaceflight_target_day], [spaceflight_target_percent], "kx", ms=8,
                        label=f"target {spaceflight_target_percent:g} %")
            axs[1].legend(fontsize=8)
    return save_figure(fig, path, caption)


# ---------------------------------------------------------------------------------------------- Fig. 7
def fig7(section: Section, panels: Sequence[tuple], path, caption: str = "", eps_xx=None, nc_mm=None) -> Path:
    """A row of maps with shared colour limits per kind (paper Fig. 7: fbm changes and fbm after 40 years).

    Args:
        section: the section (geometry).
        panels: ``(title, grid (ny, nz) or (n,), kind)`` with ``kind`` a field name of
            :data:`taichi_bone.maps.STYLES` (``fbm_change``, ``fbm``, ``mu``, ``chi_per_day``, ...);
            panels of the same kind share their colour limits.
        eps_xx, nc_mm: neutral axis and NC drawn on every map.
    """
    if not panels:
        raise BadInput("fig7 needs at least one (title, grid, kind) panel")
    grids = []
    for title, grid, kind in panels:
        g = np.asarray(grid, dtype=np.float64)
        grids.append((title, section.scatter(g) if g.ndim == 1 else g, kind))
    limits = {}
    for kind in {k for _, _, k in grids}:
        values = np.concatenate([g.ravel() for _, g, k in grids if k == kind])
        if kind == "fbm_change":  # from the data here: a 6-month change is far smaller than the fixed ±0.3
            m = nice_limit(float(np.nanmax(np.abs(values)))) if np.isfinite(values).any() else 1.0
            limits[kind] = (-m, m)
        else:
            limits[kind] = limits_from_data(kind, values)
    fig = new_figure(figsize=(4.6 * len(grids), 4.2))
    axs = np.atleast_1d(fig.subplots(1, len(grids)))
    for ax, (title, g, kind), letter in zip(axs, grids, "abcdefghij"):
        draw_map(ax, section, g, name=kind, vmin=limits[kind][0], vmax=limits[kind][1], eps_xx=eps_xx,
                 nc_mm=nc_mm)
        ax.set_title(f"({letter}) {title}", loc="left", fontsize=10)
    return save_figure(fig, path, caption)


# ---------------------------------------------------------------------------------------------- Figs. 8, 9
def _profile_rows(fig, rows: Mapping[str, Mapping[str, Profile]], styles=None) -> None:
    axs = np.atleast_2d(fig.subplots(len(rows), 2, squeeze=False))
    for r, (quantity, curves) in enumerate(rows.items()):
        for c, axis in enumerate(("y", "z")):
            ax = axs[r, c]
            for i, (label, prof) in enumerate(curves.items()):
                x = prof.y_mm if axis == "y" else prof.z_mm
                v = prof.along_y if axis == "y" else prof.along_z
                kw = (styles or {}).get(label, {})
                ax.plot(x, v, lw=1.4, label=label, color=kw.get("color", f"C{i}" if i else "0.35"),
                        ls=kw.get("ls", "-"))
            ax.axvline(0.0, color="0.85", lw=0.8)
            ax.set_xlabel(("y, antero-posterior" if axis == "y" else "z, medio-lateral") + " from the NC (mm)")
            ax.set_ylabel(LABELS.get(quantity, quantity))
            ax.set_title(f"({'abcdefghij'[r]}) {quantity} along {axis}", loc="left", fontsize=10)
            if r == 0 and c == 1:
                ax.legend(fontsize=7)


def fig8(rows: Mapping[str, Mapping[str, Profile]], path, caption: str = "") -> Path:
    """Profiles along y and z through the NC at several times, one row per quantity (paper Fig. 8 a-d).

    Args:
        rows: ``{quantity: {time label: Profile}}``, e.g. ``{"fbm": ..., "mu_micro": ..., "mu_tissue": ...,
            "chi_per_day": ...}``; see :func:`profiles_from_result`.
    """
    if not rows:
        raise BadInput("fig8 needs at least one quantity")
    fig = new_figure(figsize=(9.0, 2.9 * len(rows)))
    _profile_rows(fig, rows)
    return save_figure(fig, path, caption)


def fig9(curves: Mapping[str, Profile], path, caption: str = "", quantity: str = "fbm") -> Path:
    """fbm along y and z: the initial profile and the profiles after a scenario for several runs (paper Fig. 9).

    Args:
        curves: ``{label: Profile}``, e.g. ``initial``, ``no mechanics``, ``micro SED``, ``tissue SED``.
    """
    if not curves:
        raise BadInput("fig9 needs at least one profile")
    fig = new_figure(figsize=(9.0, 3.6))
    _profile_rows(fig, {quantity: curves})
    return save_figure(fig, path, caption)


# ---------------------------------------------------------------------------------------------- Fig. 10
def fig10(curves: Mapping[str, tuple], path, caption: str = "", quantity: str = "fbm") -> Path:
    """One RVE's fbm against time for several mechanics steps Δt_mech (paper Appendix, Fig. 10).

    Args:
        curves: ``{label (e.g. "Δt = 2 yr"): (t_day (T,), fbm (T,))}``; see :func:`rve_series_from_result`.
    """
    if not curves:
        raise BadInput("fig10 needs at least one curve")
    fig = new_figure(figsize=(5.2, 3.9))
    ax = fig.add_subplot()
    for label, xy in curves.items():
        t, v = _curve(xy)
        ax.plot(t / DAYS_PER_YEAR, v, lw=1.4, label=label)
    ax.set_xlabel("time (years)")
    ax.set_ylabel(LABELS.get(quantity, quantity))
    ax.legend(fontsize=8)
    return save_figure(fig, path, caption)


def lambda_study(lambdas: Sequence[float], gain_percent: Sequence[float], path, caption: str = "",
                 curves: Mapping[str, tuple] | None = None) -> Path:
    """Bone area regained after reloading against λ (a), and optionally the area curves of each run (b).

    Args:
        lambdas: (L,) values of λ.
        gain_percent: (L,) regained total bone area over the reloading period (percentage points).
        curves: ``{label: (t_day, bone_area_mm2)}`` of the runs.
    """
    lam, gain = _curve((lambdas, gain_percent))
    n = 2 if curves else 1
    fig = new_figure(figsize=(4.8 * n, 3.8))
    axs = np.atleast_1d(fig.subplots(1, n))
    axs[0].plot(lam, gain, "o-", color="k")
    axs[0].set_xlabel("λ (-)")
    axs[0].set_ylabel("area regained after reloading (%)")
    axs[0].set_title("(a)", loc="left")
    if curves:
        _area_panel(axs[1], curves, "(b) spaceflight and reloading", None, years=False)
    return save_figure(fig, path, caption)


# ---------------------------------------------------------------------------------------------- from results
def nc_index(res, i: int, member: int = 0) -> tuple[int, int, float, float]:
    """``(row, column, y_nc_mm, z_nc_mm)`` of the grid node nearest the NC of snapshot ``i`` (the centre of
    the mask when the result holds no NC)."""
    if "y_nc_mm" in res.series_names and res.has_data("y_nc_mm"):
        y_nc, z_nc = float(res.series("y_nc_mm", member)[i]), float(res.series("z_nc_mm", member)[i])
        if np.isfinite(y_nc) and np.isfinite(z_nc):
            return (int(np.argmin(np.abs(res.y_mm - y_nc))), int(np.argmin(np.abs(res.z_mm - z_nc))), y_nc, z_nc)
    rows, cols = np.nonzero(res.mask)
    r, c = int(round(rows.mean())), int(round(cols.mean()))
    return r, c, float(res.y_mm[r]), float(res.z_mm[c])


def _time_index(res, t_day: float) -> int:
    i = int(np.argmin(np.abs(res.times - t_day)))
    if abs(res.times[i] - t_day) > 1e-6 * max(1.0, abs(t_day)):
        raise BadInput(f"no snapshot at t = {t_day} day in {res.path.name}; snapshots: {res.times.tolist()}")
    return i


def profiles_from_result(result_path, name: str, times_day: Sequence[float], member: int = 0,
                         nc_time_day: float = 0.0) -> dict[str, Profile]:
    """Profiles of one field along y and z through the NC (of the snapshot at ``nc_time_day``), per time.

    Returns:
        ``{"t = X yr": Profile}`` with coordinates relative to the NC, ready for :func:`fig8`/:func:`fig9`.
        ``name = "fbm_change"`` gives the change since the first snapshot.
    """
    from .results import open_result

    res = open_result(result_path)
    r, c, y_nc, z_nc = nc_index(res, _time_index(res, nc_time_day), member)
    out = {}
    for t in times_day:
        i = _time_index(res, t)
        if name == "fbm_change":
            g = res.field("fbm", i, member=member) - res.field("fbm", 0, member=member)
        else:
            g = res.field(name, i, member=member)
        out[f"t = {t / DAYS_PER_YEAR:g} yr"] = Profile(res.y_mm - y_nc, g[:, c], res.z_mm - z_nc, g[r, :])
    return out


def rve_series_from_result(result_path, y_mm: float, z_mm: float, name: str = "fbm", member: int = 0,
                           relative_to_nc: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``(t_day, values)`` of one field at the node nearest (y, z) (mm, from the initial NC by default)."""
    from .results import open_result

    res = open_result(result_path)
    _, _, y_nc, z_nc = nc_index(res, 0, member) if relative_to_nc else (0, 0, 0.0, 0.0)
    r = int(np.argmin(np.abs(res.y_mm - (y_mm + y_nc))))
    c = int(np.argmin(np.abs(res.z_mm - (z_mm + z_nc))))
    if not res.mask[r, c]:
        raise BadInput(f"the point (y, z) = ({y_mm}, {z_mm}) mm lies outside the section; pick a point inside")
    return res.times.copy(), res.field(name, member=member)[:, r, c]


def area_curves_from_result(result_path, labels: Sequence[str] | None = None) -> dict[str, tuple]:
    """``{label: (t_day, bone_area_mm2)}`` for every member of a result file (for :func:`fig6`)."""
    from .results import open_result

    res = open_result(result_path)
    area = res.series("bone_area_mm2")
    names = list(labels) if labels is not None else res.attrs.get("labels_json") or \
        [f"member {k}" for k in range(res.n_members)]
    if len(names) != res.n_members:
        raise BadInput(f"{len(names)} labels for {res.n_members} members; give one label per member")
    return {str(lab): (res.times.copy(), area[k]) for k, lab in enumerate(names)}


# ---------------------------------------------------------------------------------------------- BMD
#: the series of :func:`bmd`'s two panels: (name, label)
BMD_TOTALS = (("vBMD_section_mg_cm3", "vBMD (QCT-like)"), ("aBMD_g_cm2", "aBMD (DXA-like)"),
              ("bone_area_mm2", "bone area"))
BMD_THIRDS = (("bone_area_periosteal_third_mm2", "periosteal third"), ("bone_area_middle_third_mm2", "middle third"),
              ("bone_area_endocortical_third_mm2", "endocortical third"))


def bmd_series_from_result(result_path, member: int = 0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``(t_day (T,), {series: (T,)})`` of the series :func:`bmd` draws, from a result file written with the
    mineral option."""
    from .results import open_result

    res = open_result(result_path)
    names = [n for n, _ in BMD_TOTALS + BMD_THIRDS]
    missing = [n for n in names if n not in res.series_names]
    if missing:
        raise BadInput(f"{result_path} holds no {missing[0]}; run with [run] mineral = true to get the BMD series")
    return res.times.copy(), {n: res.series(n, member) for n in names}


def bmd(t_day: np.ndarray, series: Mapping[str, np.ndarray], path, caption: str = "") -> Path:
    """The densities a clinic measures against time, in % of their initial value: (a) the section's vBMD, aBMD
    and total bone area; (b) the bone area of the periosteal, middle and endocortical thirds of the cortex.

    Args:
        t_day: (T,) times (day); series: ``{name: (T,)}`` with the names of :data:`BMD_TOTALS` and
            :data:`BMD_THIRDS` (:func:`bmd_series_from_result`).
    """
    fig = new_figure(figsize=(10.0, 3.9))
    axs = fig.subplots(1, 2)
    x = np.asarray(t_day, dtype=np.float64) / DAYS_PER_YEAR
    for ax, group, title in ((axs[0], BMD_TOTALS, "(a) section"), (axs[1], BMD_THIRDS, "(b) cortical thirds")):
        for name, label in group:
            ax.plot(x, _relative_percent(series[name]), lw=1.5, label=label, marker="." if x.size < 40 else None)
        ax.axhline(0.0, color="0.8", lw=0.8)
        ax.set_xlabel("time (years)")
        ax.set_ylabel("change from t = 0 (%)")
        ax.set_title(title, loc="left", fontsize=10)
        ax.legend(fontsize=8)
    return save_figure(fig, path, caption)


# ---------------------------------------------------------------------------------------------- treatments
#: the series of a treated run's response that :func:`treatment` draws where the file holds them: (name, label)
TREATMENT_RESPONSE = (("bone_area_mm2", "bone area"), ("vBMD_section_mg_cm3", "vBMD (QCT-like)"),
                      ("aBMD_g_cm2", "aBMD (DXA-like)"))


def serum_series_names(series_names) -> list[str]:
    """The drugs' serum series among ``series_names``, in the order of the drug registry."""
    from .treatments import DRUGS
    return [f"{d}_serum_ng_per_mL" for d in DRUGS if f"{d}_serum_ng_per_mL" in series_names]


def treatment_series_from_result(result_path, member: int = 0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``(t_day (T,), {series: (T,)})`` of a treated run's result: each drug's serum concentration (ng/mL) and the
    series of :data:`TREATMENT_RESPONSE` it holds.

    Raises:
        BadInput: the file holds no drug (an untreated run).
    """
    from .results import open_result
    return _treatment_series(open_result(result_path), member)


def _treatment_series(res, member: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    # treatment_series_from_result of an open Result
    drugs = serum_series_names(res.series_names)
    if not drugs:
        raise BadInput(f"{res.path} holds no drug's serum concentration; it is not a treated run "
                       "(give [[scenario.treatments]], docs/treatments.md)")
    names = drugs + [n for n, _ in TREATMENT_RESPONSE if n in res.series_names]
    return res.times.copy(), {n: res.series(n, member) for n in names}


def treatment(t_day: np.ndarray, series: Mapping[str, np.ndarray], path, caption: str = "",
              section: Section | None = None, fbm_change=None, pk=None) -> Path:
    """A treated run: (a) each drug's serum concentration (ng/mL) against time; (b) the bone area, and the vBMD and
    aBMD where given, in % of their initial value; (c) with ``section`` and ``fbm_change``, the map of the change of
    fbm at the end.

    Args:
        t_day: (T,) times (day); series: ``{name: (T,)}`` (:func:`treatment_series_from_result`).
        section: the section of the map; fbm_change: (ny, nz) fbm(end) − fbm(0), NaN outside.
        pk: ``(grid_day (G,), {drug: (G,)})`` the serum on the PK grid (:class:`taichi_bone.treatments.Course`),
            drawn as the curve with the snapshots' values as points; without it the snapshots' values are joined.
    """
    drugs = serum_series_names(series)
    if not drugs:
        raise BadInput("the treatment figure needs a drug's serum series (NAME_serum_ng_per_mL)")
    with_map = section is not None and fbm_change is not None
    fig = new_figure(figsize=(14.0 if with_map else 10.0, 3.9))
    axs = fig.subplots(1, 3 if with_map else 2)
    x = np.asarray(t_day, dtype=np.float64) / DAYS_PER_YEAR
    marker = "." if x.size < 40 else None
    for name in drugs:
        drug = name.removesuffix("_serum_ng_per_mL")
        if pk is not None and drug in pk[1]:    # the saw-tooth between snapshots, from the PK grid
            (line,) = axs[0].plot(np.asarray(pk[0]) / DAYS_PER_YEAR, pk[1][drug], lw=1.0, label=drug)
            axs[0].plot(x, series[name], ls="none", marker=".", color=line.get_color(), label=f"{drug}, snapshots")
        else:
            axs[0].plot(x, series[name], lw=1.2, label=drug, marker=marker)
    axs[0].set_ylabel("serum concentration (ng/mL)")
    axs[0].set_title("(a) drug", loc="left", fontsize=10)
    for name, label in TREATMENT_RESPONSE:
        if name in series:
            axs[1].plot(x, _relative_percent(series[name]), lw=1.5, label=label, marker=marker)
    axs[1].axhline(0.0, color="0.8", lw=0.8)
    axs[1].set_ylabel("change from t = 0 (%)")
    axs[1].set_title("(b) bone", loc="left", fontsize=10)
    for ax in axs[:2]:
        ax.set_xlabel("time (years)")
        ax.legend(fontsize=8)
    if with_map:
        lo, hi = limits_from_data("fbm_change", np.asarray(fbm_change))
        draw_map(axs[2], section, fbm_change, name="fbm_change", vmin=lo, vmax=hi)
        axs[2].set_title(f"(c) Δfbm at {x[-1]:.3g} years", loc="left", fontsize=10)
    return save_figure(fig, path, caption)


def treatment_from_result(result_path, path, what: str, member: int = 0) -> Path:
    """:func:`treatment` of one member of a treated run's result file, the map being fbm at the end minus fbm at 0;
    the caption starts with ``what`` (the run)."""
    from .results import open_result
    res = open_result(result_path)
    first, last = (res.field("fbm", i, member=member) for i in (0, res.n_times - 1))
    pk = None
    if isinstance(res.attrs.get("scenario_json"), Mapping):   # the PK solved again from the stored schedule (host)
        from .scenarios import Scenario
        from .treatments import course
        scen = Scenario.from_dict(dict(res.attrs["scenario_json"]))
        c = course(scen.treatments, scen.duration_days)
        pk = (c.grid_day, c.serum_ng_per_mL)
    return treatment(*_treatment_series(res, member), path, section=res.section(),
                     fbm_change=last - first, pk=pk, caption=treatment_caption(what, res.series_names))


def treatment_caption(what: str, series_names) -> str:
    """The caption of :func:`treatment` for the run ``what`` whose series are ``series_names``."""
    drugs = ", ".join(n.removesuffix("_serum_ng_per_mL") for n in serum_series_names(series_names))
    return f"{what}: serum concentration of {drugs}, bone area (and BMD) against time, change of fbm at the end"


# ---------------------------------------------------------------------------------------------- index
def write_index(out_dir, entries, title: str = "Figures") -> Path:
    """Write ``out_dir/figures.md`` listing the figures with their captions.

    Args:
        entries: ``(path, caption)`` pairs or dicts with ``path``, ``caption`` and optional ``title``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# {title}", ""]
    for e in entries:
        if isinstance(e, Mapping):
            p, cap, head = Path(e["path"]), e.get("caption", ""), e.get("title")
        else:
            p, cap = Path(e[0]), e[1]
            head = None
        try:
            rel = p.resolve().relative_to(out.resolve())
        except ValueError:
            rel = p
        head = head or p.stem
        lines += [f"## {head}", "", f"![{head}]({rel.as_posix()})", "", cap, ""]
    path = out / "figures.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path
