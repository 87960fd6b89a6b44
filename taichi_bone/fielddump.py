"""Field pictures: maps of the section per mechanics interval, and an animated GIF of a run.

Every map is drawn in the model frame (MODEL_SPEC §1): horizontal axis z (medio-lateral, + lateral),
vertical axis y (antero-posterior, + anterior), both in mm. Each map shows the section outline (the
sub-periosteal mask), the neutral axis (the ε_xx = 0 contour, dashed; paper Fig. 5c) and the normal force
centre (+) when they are known, with a colour bar whose limits are FIXED for the whole run, so frames can
be compared and animated (paper Figs. 7-8 show fbm, its change, μ and the turnover χ_BV).

Everything is drawn headless on :class:`matplotlib.figure.Figure` with the Agg canvas; pyplot and its
global state are never used here.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from .errors import BadInput
from .section import Section

__all__ = [
    "DEFAULT_FIELDS",
    "STYLES",
    "MapStyle",
    "SnapshotDumper",
    "draw_map",
    "dump_result",
    "dump_snapshot",
    "make_gif",
    "mechanics_maps",
    "new_figure",
    "render_map",
    "save_figure",
]

DAYS_PER_YEAR = 365.0  # MODEL_SPEC §1 (units.DAYS_PER_YEAR; repeated to keep this layer free of model imports)


@dataclass(frozen=True)
class MapStyle:
    """How one field is drawn: label with units, colour map, fixed limits (None: from the data, once)."""

    label: str
    cmap: str
    vmin: float | None
    vmax: float | None
    symmetric: bool = False  # limits ±max|value| when taken from the data


STYLES: dict[str, MapStyle] = {
    "fbm": MapStyle("bone matrix volume fraction f_bm (-)", "viridis", 0.0, 1.0),
    "fbm_change": MapStyle("change of f_bm since t = 0 (-)", "RdBu", -0.3, 0.3, symmetric=True),
    "mu": MapStyle("mechanical stimulus μ (-)", "RdBu", -1.0, 1.0, symmetric=True),
    "mu_micro": MapStyle("μ from the microscopic SED (-)", "RdBu", -1.0, 1.0, symmetric=True),
    "mu_tissue": MapStyle("μ from the tissue SED (-)", "RdBu", -1.0, 1.0, symmetric=True),
    "chi_per_day": MapStyle("turnover χ_BV (1/day)", "magma", 0.0, None),
    "psi_micro_GPa": MapStyle("bone matrix SED Ψ_micro (GPa)", "inferno", 0.0, None),
    "psi_tissue_GPa": MapStyle("tissue SED Ψ_tissue (GPa)", "inferno", 0.0, None),
    "eps_xx": MapStyle("axial strain ε_xx (-)", "PuOr", None, None, symmetric=True),
    "sigma_xx_GPa": MapStyle("axial stress σ_xx (GPa)", "PuOr", None, None, symmetric=True),
    "C1111_GPa": MapStyle("tissue stiffness C_1111 (GPa)", "cividis", 0.0, None),
    "W_micro_GPa": MapStyle("Ψ_micro / ε_xx² (GPa)", "cividis", 0.0, None),
    "OCp_pM": MapStyle("precursor osteoclasts OCp (pM)", "Purples", 0.0, None),
    "OCa_pM": MapStyle("active osteoclasts OCa (pM)", "Purples", 0.0, None),
    "OBp_pM": MapStyle("precursor osteoblasts OBp (pM)", "Greens", 0.0, None),
    "OBa_pM": MapStyle("active osteoblasts OBa (pM)", "Greens", 0.0, None),
}

#: Fields pictured per interval: fbm, its change, μ (micro and tissue where stored), turnover.
DEFAULT_FIELDS = ("fbm", "fbm_change", "mu", "mu_micro", "mu_tissue", "chi_per_day")

FIGSIZE = (5.6, 4.6)
DPI = 100


def style_for(name: str) -> MapStyle:


    """The :class:`MapStyle` of a field name (a neutral style for unknown names)."""
    return STYLES.get(name, MapStyle(name, "viridis", None, None))


def new_figure(figsize=FIGSIZE, dpi: int = DPI, layout: str | None = "constrained") -> Figure:
    """A Figure on the Agg canvas (no pyplot, no global state)."""
    fig = Figure(figsize=figsize, dpi=dpi, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path, caption: str = "") -> Path:
    """Save ``fig`` as PNG (fixed size: no tight bounding box) with the caption in the PNG metadata."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    meta = {"Software": "taichi-bone"}
    if caption:
        meta["Description"] = caption
    fig.savefig(p, format="png", metadata=meta, facecolor="white")
    return p


def nice_limit(x: float) -> float:
    """Round ``x > 0`` up to 1, 2, 2.5 or 5 times a power of ten (colour-bar limits)."""
    if not (x > 0 and math.isfinite(x)):
        return 1.0
    e = math.floor(math.log10(x))
    for m in (1.0, 2.0, 2.5, 5.0, 10.0):
        if x <= m * 10 ** e * (1 + 1e-12):
            return m * 10 ** e
    return 10.0 ** (e + 1)


def limits_from_data(name: str, values: np.ndarray) -> tuple[float, float]:
    """Fixed (vmin, vmax) for ``name``: the style's fixed limits, the missing ones from ``values``."""
    st = style_for(name)
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if st.vmin is not None and st.vmax is not None:
        return st.vmin, st.vmax
    if v.size == 0:
        return (st.vmin if st.vmin is not None else 0.0), (st.vmax if st.vmax is not None else 1.0)
    if st.symmetric:
        m = nice_limit(float(np.abs(v).max()))
        return -m, m
    lo = st.vmin if st.vmin is not None else -nice_limit(-float(v.min())) if v.min() < 0 else 0.0
    hi = st.vmax if st.vmax is not None else nice_limit(float(v.max())) if v.max() > 0 else 1.0
    return lo, hi


def _grid(section: Section, values) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64)
    if a.shape == section.shape:
        return a
    n = int(section.mask.sum())
    if a.shape == (n,):
        return section.scatter(a)
    raise BadInput(f"a field to picture must be (n,) = ({n},) node values or a (ny, nz) = {section.shape} grid, "
                   f"got shape {a.shape}")


def outline_segments(section: Section) -> np.ndarray:
    """(m, 2, 2) segments ``[(z, y), (z, y)]`` (mm) of the pixel edges between inside and outside nodes."""
    m = np.pad(section.mask, 1, constant_values=False)
    h = section.spacing_mm
    segs = []
    # horizontal edges: between rows i-1 and i (padded indices), vertical edges: between columns j-1 and j
    di = m[1:, 1:-1] != m[:-1, 1:-1]            # (ny+1, nz)
    for i, j in zip(*np.nonzero(di)):
        yy = section.y0_mm + (i - 0.5) * h
        z0 = section.z0_mm + (j - 0.5) * h
        segs.append([(z0, yy), (z0 + h, yy)])
    dj = m[1:-1, 1:] != m[1:-1, :-1]            # (ny, nz+1)
    for i, j in zip(*np.nonzero(dj)):
        zz = section.z0_mm + (j - 0.5) * h
        y0 = section.y0_mm + (i - 0.5) * h
        segs.append([(zz, y0), (zz, y0 + h)])
    return np.asarray(segs, dtype=np.float64).reshape(-1, 2, 2)


def draw_map(ax, section: Section, grid, *, name: str = "", vmin: float | None = None, vmax: float | None = None,
             cmap: str | None = None, label: str | None = None, eps_xx=None, nc_mm=None, colorbar: bool = True):
    """Draw one field of the section on ``ax`` (z horizontal, y vertical, mm) and return the image.

    Args:
        ax: a matplotlib Axes.
        section: the section (geometry and outline).
        grid: (ny, nz) grid or (n,) node values.
        name: field name (picks the style of :data:`STYLES`).
        vmin, vmax, cmap, label: override the style.
        eps_xx: (ny, nz) or (n,) axial strain; its zero contour is drawn as the neutral axis.
        nc_mm: (y, z) of the normal force centre (mm), marked with +.
        colorbar: add a colour bar with the label.
    """
    st = style_for(name)
    g = _grid(section, grid)
    lo, hi = limits_from_data(name, g) if vmin is None or vmax is None else (vmin, vmax)
    lo = vmin if vmin is not None else lo
    hi = vmax if vmax is not None else hi
    h = section.spacing_mm
    ny, nz = section.shape
    y = section.y0_mm + h * np.arange(ny)
    z = section.z0_mm + h * np.arange(nz)
    extent = (z[0] - h / 2, z[-1] + h / 2, y[0] - h / 2, y[-1] + h / 2)
    masked = np.ma.masked_invalid(g)
    im = ax.imshow(masked, origin="lower", extent=extent, cmap=cmap or st.cmap, vmin=lo, vmax=hi,
                   interpolation="nearest")
    ax.add_collection(LineCollection(outline_segments(section), colors="k", linewidths=0.9))
    if eps_xx is not None:
        e = _grid(section, eps_xx)
        fin = e[np.isfinite(e)]
        if fin.size and fin.min() < 0 < fin.max():
            ax.contour(z, y, np.ma.masked_invalid(e), levels=[0.0], colors="k", linewidths=1.0,
                       linestyles="--")
    if nc_mm is not None and all(np.isfinite(nc_mm)):
        ax.plot([nc_mm[1]], [nc_mm[0]], marker="+", color="k", ms=9, mew=1.5)
    ax.set_aspect("equal")
    ax.set_xlabel("z, medio-lateral (mm, + lateral)")
    ax.set_ylabel("y, antero-posterior (mm, + anterior)")
    if colorbar:
        extend = "neither"
        fin = g[np.isfinite(g)]
        if fin.size:
            extend = {(False, False): "neither", (True, False): "min", (False, True): "max",
                      (True, True): "both"}[(bool(fin.min() < lo), bool(fin.max() > hi))]
        ax.figure.colorbar(im, ax=ax, label=label or st.label, extend=extend, shrink=0.9)
    return im


def render_map(path, section: Section, grid, *, name: str = "", title: str = "", caption: str = "",
               **kw) -> Path:
    """One map (see :func:`draw_map`) as a fixed-size PNG; returns its path.

    A fixed layout (no constrained layout, which took half the rendering time) keeps per-interval dumps cheap.
    """
    fig = new_figure(layout=None)
    fig.subplots_adjust(left=0.13, right=0.97, bottom=0.11, top=0.88)
    ax = fig.add_subplot()
    draw_map(ax, section, grid, name=name, **kw)
    if title:
        ax.set_title(title, fontsize=10)
    return save_figure(fig, path, caption or title)


class MapAnimator:
    """Frames of one field on a fixed figure, rendered by blitting.

    The axes, outline style, labels and colour bar (fixed limits) are drawn once; each frame restores that
    background and draws only the image, the outline, the neutral axis, the NC marker and the title, about
    ten times faster than drawing a new figure per frame (what makes per-interval dumps cheap).
    """

    def __init__(self, section: Section, name: str, vmin: float, vmax: float, first_grid):
        self.section = section
        fig = new_figure(layout=None)
        fig.subplots_adjust(left=0.13, right=0.97, bottom=0.11, top=0.88)
        ax = fig.add_subplot()
        self.im = draw_map(ax, section, first_grid, name=name, vmin=vmin, vmax=vmax)
        self.outline = ax.collections[0]
        self.title = ax.set_title("", fontsize=10)
        (self.nc,) = ax.plot([np.nan], [np.nan], marker="+", color="k", ms=9, mew=1.5)
        for artist in (self.im, self.outline, self.title, self.nc):
            artist.set_animated(True)
        self.fig, self.ax = fig, ax
        h = section.spacing_mm
        ny, nz = section.shape
        self.y = section.y0_mm + h * np.arange(ny)
        self.z = section.z0_mm + h * np.arange(nz)
        fig.canvas.draw()
        self.background = fig.canvas.copy_from_bbox(fig.bbox)

    def frame(self, path, grid, title: str = "", eps_xx=None, nc_mm=None) -> Path:
        """Write one frame as PNG and return its path."""
        import imageio.v3 as iio

        canvas, ax = self.fig.canvas, self.ax
        canvas.restore_region(self.background)
        self.im.set_data(np.ma.masked_invalid(_grid(self.section, grid)))
        ax.draw_artist(self.im)
        ax.draw_artist(self.outline)
        if eps_xx is not None:
            e = _grid(self.section, eps_xx)
            fin = e[np.isfinite(e)]
            if fin.size and fin.min() < 0 < fin.max():
                cs = ax.contour(self.z, self.y, np.ma.masked_invalid(e), levels=[0.0], colors="k",
                                linewidths=1.0, linestyles="--")
                ax.draw_artist(cs)
                cs.remove()
        if nc_mm is not None and all(np.isfinite(nc_mm)):
            self.nc.set_data([nc_mm[1]], [nc_mm[0]])
            ax.draw_artist(self.nc)
        self.title.set_text(title)
        ax.draw_artist(self.title)
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        iio.imwrite(p, np.asarray(canvas.buffer_rgba())[..., :3].copy(), extension=".png")
        return p


def _time_label(t_day: float) -> str:
    return f"t = {t_day / DAYS_PER_YEAR:.2f} yr ({t_day:g} d)"


def _derive(section: Section, fields: Mapping[str, Any], fbm0) -> dict:
    """The fields as (ny, nz) grids, plus ``fbm_change = fbm - fbm0`` when it can be formed."""
    out = {n: _grid(section, v) for n, v in fields.items()}
    if "fbm" in out and fbm0 is not None and "fbm_change" not in out:
        out["fbm_change"] = out["fbm"] - _grid(section, fbm0)
    return out


def dump_snapshot(out_dir, section: Section, time_day: float, fields: Mapping[str, Any], *, fbm0=None,
                  index: int | None = None, names: Sequence[str] = DEFAULT_FIELDS,
                  limits: Mapping[str, tuple[float, float]] | None = None, nc_mm=None,
                  label: str = "", animators: dict | None = None) -> list[Path]:
    """Pictures of one snapshot of one member: ``out_dir/<field>/<field>_<index>.png``.

    Args:
        out_dir: folder of the pictures.
        section: the simulated section.
        time_day: snapshot time (day).
        fields: ``{name: (n,) node values or (ny, nz) grid}`` of one member; ``eps_xx`` also draws the
            neutral axis on every map.
        fbm0: initial fbm ((n,) or grid) for the ``fbm_change`` map (default: ``section.fbm``).
        index: frame number in the file name (default: the time in days).
        names: fields to picture; names absent from ``fields`` (or all NaN) are skipped.
        limits: fixed ``{name: (vmin, vmax)}`` (default: :data:`STYLES`, missing limits from this snapshot).
        nc_mm: (y, z) of the normal force centre (mm).
        label: run label added to the titles (scenario, preset).
        animators: a dict kept between calls (one :class:`MapAnimator` per field, fixed limits): frames
            are then blitted instead of drawn from scratch.

    Returns:
        The PNG paths written.
    """
    out = Path(out_dir)
    data = _derive(section, fields, section.fbm if fbm0 is None else fbm0)
    eps = data.get("eps_xx")
    paths = []
    tag = f"{index:04d}" if index is not None else f"{time_day:010.2f}d"
    for name in names:
        if name not in data:
            continue
        g = _grid(section, data[name])
        if not np.isfinite(g).any():
            continue
        lo, hi = (limits or {}).get(name) or limits_from_data(name, g)
        title = f"{name}  {_time_label(time_day)}" + (f"\n{label}" if label else "")
        path = out / name / f"{name}_{tag}.png"
        if animators is None:
            paths.append(render_map(path, section, g, name=name, vmin=lo, vmax=hi, eps_xx=eps, nc_mm=nc_mm,
                                    title=title))
        else:
            if name not in animators:
                animators[name] = MapAnimator(section, name, lo, hi, g)
            paths.append(animators[name].frame(path, g, title=title, eps_xx=eps, nc_mm=nc_mm))
    return paths


#: the GIF palette is taken from every frame subsampled by this stride in both directions
GIF_PALETTE_STRIDE = 2


def make_gif(frames: Sequence, path, fps: float = 4.0) -> Path:
    """An animated GIF (looping) from PNG paths of equal size, all frames in one 256-colour palette.

    The palette is the fast-octree quantisation of all the frames together (subsampled by
    :data:`GIF_PALETTE_STRIDE`), and every frame is mapped to it without dithering: a colour keeps its palette
    entry from frame to frame (no flicker), and the GIF takes about a tenth of the time of a palette per frame
    (Pillow's median cut, 0.4 s for 21 frames of 460x560). The frames differ from the PNGs by about 1-3 of 255
    levels on average; the PNGs are the exact pictures.
    """
    import imageio.v3 as iio
    from PIL import Image

    if not frames:
        raise BadInput("no frames to animate; write some snapshots first")
    imgs = [np.asarray(iio.imread(f))[..., :3] for f in frames]
    shape = imgs[0].shape
    imgs = [np.ascontiguousarray(im if im.shape == shape else _pad(im, shape)) for im in imgs]
    k = GIF_PALETTE_STRIDE
    sample = Image.fromarray(np.concatenate([im[::k, ::k] for im in imgs], axis=0))
    palette = sample.quantize(256, method=Image.Quantize.FASTOCTREE)
    pics = [Image.fromarray(im).quantize(palette=palette, dither=Image.Dither.NONE) for im in imgs]
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    pics[0].save(p, format="GIF", save_all=True, append_images=pics[1:], duration=int(1000 / fps), loop=0)
    return p


def _pad(im: np.ndarray, shape) -> np.ndarray:
    out = np.full(shape, 255, dtype=im.dtype)
    h, w = min(shape[0], im.shape[0]), min(shape[1], im.shape[1])
    out[:h, :w] = im[:h, :w]
    return out


class SnapshotDumper:
    """Picture a running simulation: call it with each snapshot, then :meth:`finish` for the GIFs.

    Args:
        out_dir: folder of the pictures.
        section: the simulated section.
        fbm0: (n,) initial fbm (default ``section.fbm``).
        names: fields to picture (default :data:`DEFAULT_FIELDS`).
        member: ensemble member pictured.
        limits: fixed colour limits; limits that the style leaves open are taken from the first snapshot
            that has the field and then kept for the whole run.
        every_snapshot: picture every snapshot, not only those right after a mechanics update.
        label: text added to the titles (scenario, preset).
    """

    def __init__(self, out_dir, section: Section, fbm0=None, names: Sequence[str] = DEFAULT_FIELDS,
                 member: int = 0, limits: Mapping[str, tuple[float, float]] | None = None,
                 every_snapshot: bool = False, label: str = ""):
        self.out_dir, self.section, self.member = Path(out_dir), section, member
        self.fbm0 = section.fbm if fbm0 is None else fbm0
        self.names, self.every, self.label = tuple(names), every_snapshot, label
        self.limits = dict(limits or {})
        self.frames: dict[str, list[Path]] = {}
        self.count = 0
        self._pending = None
        self.gifs: dict[str, Path] = {}
        self._animators: dict = {}

    def __call__(self, snap) -> list[Path]:
        """Picture ``snap`` (an object with ``time_day``, ``fields`` {name: (K, n)}, ``series`` {name: (K,)}
        and optionally ``mechanics_update``) if it starts a mechanics interval (or is the first one)."""
        dump = self.every or self.count == 0 or bool(getattr(snap, "mechanics_update", True))
        if not dump:
            self._pending = snap
            return []
        self._pending = None
        return self._dump(snap)

    def _dump(self, snap) -> list[Path]:
        k = self.member
        fields = {n: np.asarray(v)[k] for n, v in snap.fields.items()}
        series = getattr(snap, "series", {}) or {}
        nc = None
        if "y_nc_mm" in series and "z_nc_mm" in series:
            nc = (float(np.asarray(series["y_nc_mm"]).reshape(-1)[k]),
                  float(np.asarray(series["z_nc_mm"]).reshape(-1)[k]))
        data = _derive(self.section, fields, self.fbm0)
        for name in self.names:
            if name in data and name not in self.limits and np.isfinite(np.asarray(data[name], float)).any():
                self.limits[name] = limits_from_data(name, data[name])
        paths = dump_snapshot(self.out_dir, self.section, float(snap.time_day), data, fbm0=self.fbm0,
                              index=self.count, names=self.names, limits=self.limits, nc_mm=nc, label=self.label,
                              animators=self._animators)
        for p in paths:
            self.frames.setdefault(p.parent.name, []).append(p)
        self.count += 1
        return paths

    def finish(self, fps: float = 4.0) -> Path | None:
        """Picture the last snapshot if it was skipped, write one GIF per field; returns the fbm GIF (or the
        first one, or None without frames)."""
        if self._pending is not None:
            self._dump(self._pending)
            self._pending = None
        for name, frames in self.frames.items():
            self.gifs[name] = make_gif(frames, self.out_dir / f"{name}.gif", fps=fps)
        if not self.gifs:
            return None
        return self.gifs.get("fbm", next(iter(self.gifs.values())))


def dump_result(result_path, out_dir, fields: Sequence[str] = DEFAULT_FIELDS, member: int = 0,
                gif: bool = True, fps: float = 4.0) -> list[Path]:
    """Pictures of every snapshot of a result file, with colour limits fixed over the whole run.

    Args:
        result_path: a result file written by :class:`taichi_bone.results.ResultWriter`.
        out_dir: folder of the pictures.
        fields: fields to picture (absent or empty ones are skipped; ``fbm_change`` is derived).
        member: ensemble member.
        gif: also write ``<field>.gif`` per field.

    Returns:
        The PNG (and GIF) paths written.
    """
    from .results import open_result

    res = open_result(result_path)
    if not 0 <= member < res.n_members:
        raise BadInput(f"member {member} does not exist; the result has members 0..{res.n_members - 1}")
    section = res.section()
    if res.n_times == 0:
        raise BadInput(f"{res.path.name} holds no complete snapshot yet; nothing to picture")
    fbm0 = res.field("fbm", 0, member=member) if res.has_data("fbm") else section.fbm
    stored = [n for n in set(fields) | {"eps_xx", "fbm"} if n in res.field_names and res.has_data(n)]
    data = {n: res.field(n, member=member) for n in stored}     # (nt, ny, nz)
    if "fbm" in data:
        data["fbm_change"] = data["fbm"] - fbm0[None]
    limits = {n: limits_from_data(n, data[n]) for n in fields if n in data}
    nc = None
    if "y_nc_mm" in res.series_names and res.has_data("y_nc_mm"):
        nc = np.stack([res.series("y_nc_mm", member), res.series("z_nc_mm", member)], axis=1)
    label = " ".join(f"{k} {res.attrs[k]}" for k in ("preset",) if k in res.attrs)
    paths: list[Path] = []
    frames: dict[str, list[Path]] = {}
    for i, t in enumerate(res.times):
        snap = {n: v[i] for n, v in data.items()}
        ps = dump_snapshot(out_dir, section, float(t), snap, fbm0=fbm0, index=i, names=fields, limits=limits,
                           nc_mm=None if nc is None else nc[i], label=label)
        for p in ps:
            frames.setdefault(p.parent.name, []).append(p)
        paths += ps
    if gif:
        for name, fr in frames.items():
            paths.append(make_gif(fr, Path(out_dir) / f"{name}.gif", fps=fps))
    return paths


def mechanics_maps(section: Section, sol, out_dir,
                   names: Sequence[str] = ("C1111_GPa", "eps_xx", "sigma_xx_GPa", "psi_micro_GPa",
                                           "psi_tissue_GPa"), label: str = "") -> list[Path]:
    """Maps of one beam solution (``taichi-bone mechanics``): stiffness, strain, stress and SEDs.

    Args:
        section: the section solved.
        sol: a beam solution with (n,) node arrays named as ``names`` and scalars ``y_nc_mm``, ``z_nc_mm``
            (attributes or mapping keys).
        out_dir: folder of the PNGs ``mechanics_<name>.png``.
    """
    get = (lambda k: sol.get(k)) if isinstance(sol, Mapping) else (lambda k: getattr(sol, k, None))
    eps = get("eps_xx")
    y_nc, z_nc = get("y_nc_mm"), get("z_nc_mm")
    nc = (float(y_nc), float(z_nc)) if y_nc is not None and z_nc is not None else None
    paths = []
    for name in names:
        v = get(name)
        if v is None:
            continue
        title = f"{name}, one beam solve" + (f"\n{label}" if label else "")
        paths.append(render_map(Path(out_dir) / f"mechanics_{name}.png", section, v, name=name, eps_xx=eps,
                                nc_mm=nc, title=title))
    return paths
