"""Dumping a run's fields as pictures: maps per mechanics interval while it runs, or of a result file, and one
animated GIF per field (the drawing itself lives in :mod:`taichi_bone.maps`).

:class:`SnapshotDumper` draws in a background process by default, so that the pictures do not hold up the
simulation (Taichi keeps the GIL during a kernel launch, so a thread would not overlap them); the pictures are
the same bytes as when drawn in the foreground (``background=False``). matplotlib is imported only where a
picture is drawn.
"""
from __future__ import annotations

import os
import pickle
import queue
import subprocess
import sys
import threading
import traceback
import weakref
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import speedups
from .errors import BadInput
from .section import Section
from .stimulus import COUPLED
from .units import DAYS_PER_YEAR

__all__ = [
    "DEFAULT_FIELDS",
    "SnapshotDumper",
    "dump_result",
    "dump_snapshot",
    "mechanics_maps",
    "release_started",
    "start_picture_processes",
]


#: Fields pictured per interval: fbm, its change, μ (and μ of every stimulus kind with a SED), turnover.
DEFAULT_FIELDS = ("fbm", "fbm_change", "mu", *(f"mu_{kind.name}" for kind in COUPLED), "chi_per_day")

#: a :class:`SnapshotDumper` draws in this many background processes at most (one per core; each takes whole
#: fields, so that its frames are those drawn in the foreground)
PICTURE_PROCESSES = 2
#: scheduling niceness of the picture processes: they never slow the simulation's own start and kernels
PICTURE_NICENESS = 10
#: the whole-run figures a :class:`SnapshotDumper` draws beside the maps (:meth:`SnapshotDumper.figure`): name ->
#: the function of :mod:`taichi_bone.plots` that draws it
RUN_FIGURES = {"treatment": "treatment", "bmd": "bmd"}


def _time_label(t_day: float) -> str:
    return f"t = {t_day / DAYS_PER_YEAR:.2f} yr ({t_day:g} d)"


def _as_grid(section: Section, values) -> np.ndarray:
    from .maps import as_grid
    return as_grid(section, values)


def _derive(section: Section, fields: Mapping[str, Any], fbm0) -> dict:
    """The fields as (ny, nz) grids, plus ``fbm_change = fbm - fbm0`` when it can be formed."""
    out = {n: _as_grid(section, v) for n, v in fields.items()}
    if "fbm" in out and fbm0 is not None and "fbm_change" not in out:
        out["fbm_change"] = out["fbm"] - _as_grid(section, fbm0)
    return out


def _pictured(data: Mapping[str, np.ndarray], names: Sequence[str]) -> list[str]:
    """The names of ``names`` that ``data`` holds with at least one finite value (the maps drawn)."""
    return [n for n in names if n in data and np.isfinite(np.asarray(data[n], dtype=np.float64)).any()]


def _frame_path(out_dir: Path, name: str, tag: str) -> Path:
    return Path(out_dir) / name / f"{name}_{tag}.png"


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
    from .maps import MapAnimator, limits_from_data, render_map

    data = _derive(section, fields, section.fbm if fbm0 is None else fbm0)
    eps = data.get("eps_xx")
    paths = []
    tag = f"{index:04d}" if index is not None else f"{time_day:010.2f}d"
    neutral_axis = None               # contoured once for all the snapshot's frames (animators only)
    for name in _pictured(data, names):
        g = data[name]
        lo, hi = (limits or {}).get(name) or limits_from_data(name, g)
        title = f"{name}  {_time_label(time_day)}" + (f"\n{label}" if label else "")
        path = _frame_path(out_dir, name, tag)
        if animators is None:
            paths.append(render_map(path, section, g, name=name, vmin=lo, vmax=hi, eps_xx=eps, nc_mm=nc_mm,
                                    title=title))
        else:
            if name not in animators:
                animators[name] = MapAnimator(section, name, lo, hi, g)
            if eps is not None and neutral_axis is None:
                neutral_axis = animators[name].neutral_axis(eps) or []
            paths.append(animators[name].frame(path, g, title=title, eps_xx=eps, nc_mm=nc_mm,
                                               neutral_axis=neutral_axis))
    return paths


def draw_run_figure(name: str, kwargs: dict) -> Path:
    """Draw the whole-run figure ``name`` of :data:`RUN_FIGURES` with ``kwargs``."""
    from . import plots
    return getattr(plots, RUN_FIGURES[name])(**kwargs)


class _Painter:
    """The drawing side of a :class:`SnapshotDumper`: one :class:`~taichi_bone.maps.MapAnimator` per field, the
    frames written and, at the end, one GIF per field."""

    def __init__(self, out_dir, section: Section, label: str):
        self.out_dir, self.section, self.label = Path(out_dir), section, label
        self.animators: dict = {}
        self.frames: dict[str, list[Path]] = {}

    def paint(self, time_day: float, data: dict, names: Sequence[str], limits: dict, nc, index: int) -> list[Path]:
        paths = dump_snapshot(self.out_dir, self.section, time_day, data, fbm0=None, index=index, names=names,
                              limits=limits, nc_mm=nc, label=self.label, animators=self.animators)
        for p in paths:
            self.frames.setdefault(p.parent.name, []).append(p)
        return paths

    def finish(self, fps: float) -> dict[str, Path]:
        """One GIF per field, from the frames' pictures where its animator kept them all, else from the PNGs."""
        from .maps import make_gif
        gifs = {}
        for name, frames in self.frames.items():
            kept = self.animators[name].pixels if name in self.animators else []
            gifs[name] = make_gif(kept if kept and len(kept) == len(frames) else frames, self.out_dir / f"{name}.gif",
                                  fps=fps)
        return gifs


class _PictureProcess:
    """A background painter: ``python -m taichi_bone.fielddump`` (a fresh interpreter, so neither a copy of Taichi's
    threads nor a re-import of the caller's script), fed pickled messages on its stdin by a thread, so that a full
    pipe never holds up the simulation; it answers ``finish`` on its stdout."""

    def __init__(self):
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])       # this copy of the package, whatever the cwd
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.proc = subprocess.Popen([sys.executable, "-m", "taichi_bone.fielddump"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env)
        self.outbox: queue.Queue = queue.Queue()
        self.feed_error: str | None = None
        self.feeder = threading.Thread(target=self._feed, name="taichi-bone pictures feeder", daemon=True)
        self.feeder.start()

    def begin(self, out_dir: Path, section: Section, label: str) -> None:
        """Give the process its pictures' folder, section and title label."""
        self.send(("start", out_dir, section, label))

    def send(self, message: tuple) -> None:
        """Queue one message for the process (returns at once)."""
        self.outbox.put(message)

    def _feed(self) -> None:
        try:
            while True:
                message = self.outbox.get()
                pickle.dump(message, self.proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
                self.proc.stdin.flush()
                if message[0] == "finish":
                    self.proc.stdin.close()
                    return
        except OSError:      # the process is gone; finish() reports its exit code
            return
        except Exception:    # a message that cannot be pickled: the process is told to stop, finish() says why
            self.feed_error = traceback.format_exc()
            self.proc.stdin.close()

    @staticmethod
    def release_all(workers: list) -> None:
        """End the input of every process of ``workers`` still running (each then exits without its GIFs)."""
        for w in workers:
            if w.proc.poll() is None:
                w.send(("finish", None))

    def finish(self, fps: float) -> tuple[str, Any]:
        """Ask for the GIFs; ``("ok", {name: gif})`` once every picture is written, or ``("error", text)``."""
        self.send(("finish", fps))
        try:
            reply = pickle.load(self.proc.stdout)
        except (EOFError, pickle.UnpicklingError):
            reply = None
        self.feeder.join()
        code = self.proc.wait()
        return reply or ("error", self.feed_error or f"the picture process stopped with exit code {code}")


def start_picture_processes() -> None:
    """Start the background picture processes now, ahead of the :class:`SnapshotDumper` that will take them, so that
    their own start (an interpreter and matplotlib, about a second) overlaps the caller's: the run command calls
    this first thing (:func:`taichi_bone.speedups.start_ahead`). Processes no dumper takes are let go at exit."""
    speedups.start_ahead("pictures", _PictureProcess, min(PICTURE_PROCESSES, os.cpu_count() or 1),
                         _PictureProcess.release_all)


def release_started() -> None:
    """Let the processes of :func:`start_picture_processes` that no dumper took go (a run refused or failed before
    its pictures; the run command calls this when it ends)."""
    speedups.release_started("pictures")


def _serve() -> None:
    """``python -m taichi_bone.fielddump``: paint the messages read from stdin until ``finish``, then answer
    ``("ok", gifs)`` or ``("error", traceback)`` on stdout (anything else printed goes to stderr)."""
    reply_to = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    if hasattr(os, "nice"):
        os.nice(PICTURE_NICENESS)       # the simulating process first: pictures take the idle cores
    painter, error = None, None
    try:
        from .maps import import_drawing
        import_drawing()                # while the simulation starts, before the first snapshot arrives
    except Exception:                   # reported to the dumper's finish(), as a failed picture is
        error = traceback.format_exc()
    source = sys.stdin.buffer
    while True:
        kind, *args = pickle.load(source)
        try:
            if kind == "finish" and args[0] is None:       # released unfinished: no GIFs, no answer
                return
            if kind == "finish":
                pickle.dump(("ok", painter.finish(*args)) if error is None else ("error", error), reply_to)
                reply_to.flush()
                return
            if error is None:
                if kind == "start":
                    painter = _Painter(*args)
                elif kind == "figure":
                    draw_run_figure(*args)
                else:
                    painter.paint(*args)
        except Exception:    # reported to the dumper's finish(), which raises it in the simulating process
            error = traceback.format_exc()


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
        background: draw in background processes (the default; up to :data:`PICTURE_PROCESSES`: those of
            :func:`start_picture_processes` if the caller started them, else started here, so that their imports
            overlap the simulation's start), not in the calling one. The pictures are the same bytes either way.
    """

    def __init__(self, out_dir, section: Section, fbm0=None, names: Sequence[str] = DEFAULT_FIELDS,
                 member: int = 0, limits: Mapping[str, tuple[float, float]] | None = None,
                 every_snapshot: bool = False, label: str = "", background: bool = True):
        self.out_dir, self.section, self.member = Path(out_dir), section, member
        self.fbm0 = section.fbm if fbm0 is None else fbm0
        self.names, self.every, self.label = tuple(names), every_snapshot, label
        self.limits = dict(limits or {})
        self.frames: dict[str, list[Path]] = {}
        self.count = 0
        self._pending = None
        self.gifs: dict[str, Path] = {}
        self._painter, self._workers = None, []
        if background:
            n = min(PICTURE_PROCESSES, len(self.names), os.cpu_count() or 1)
            started = speedups.take_started("pictures", n)
            self._workers = started + [_PictureProcess() for _ in range(n - len(started))]
            for worker in self._workers:
                worker.begin(self.out_dir, section, label)
            # a dumper dropped unfinished (the run failed) lets its processes go instead of leaving them waiting
            weakref.finalize(self, _PictureProcess.release_all, list(self._workers))
        else:
            self._painter = _Painter(self.out_dir, section, label)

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
        """Send one snapshot to the painter; the paths of its frames (written now, or soon in the background)."""
        from .maps import limits_from_data

        k = self.member
        fields = {n: np.asarray(v)[k] for n, v in snap.fields.items()}
        series = getattr(snap, "series", {}) or {}
        nc = None
        if "y_nc_mm" in series and "z_nc_mm" in series:
            nc = (float(np.asarray(series["y_nc_mm"]).reshape(-1)[k]),
                  float(np.asarray(series["z_nc_mm"]).reshape(-1)[k]))
        data = _derive(self.section, fields, self.fbm0)
        names = _pictured(data, self.names)
        for name in names:
            if name not in self.limits:
                self.limits[name] = limits_from_data(name, data[name])
        if self._painter is not None:
            paths = self._painter.paint(float(snap.time_day), data, names, self.limits, nc, self.count)
        else:       # field i of self.names goes to process i mod the number of processes
            for i, worker in enumerate(self._workers):
                mine = [n for n in names if self.names.index(n) % len(self._workers) == i]
                sent = {n: data[n] for n in (*mine, "eps_xx") if n in data}
                worker.send(("paint", float(snap.time_day), sent, mine, dict(self.limits), nc, self.count))
            paths = [_frame_path(self.out_dir, n, f"{self.count:04d}") for n in names]
        for p in paths:
            self.frames.setdefault(p.parent.name, []).append(p)
        self.count += 1
        return paths

    def figure(self, name: str, **kwargs) -> None:
        """Draw the whole-run figure ``name`` of :data:`RUN_FIGURES`, ``plots.<name>(**kwargs)``, in the last
        picture process (it draws the fewest maps), so that the simulating process imports no matplotlib; done by
        :meth:`finish`, which raises its errors (as a RuntimeError with the picture process's traceback)."""
        if name not in RUN_FIGURES:
            raise ValueError(f"unknown run figure {name!r}; one of {sorted(RUN_FIGURES)}")
        if self._workers:
            self._workers[-1].send(("figure", name, kwargs))
        else:                       # drawing in this process, or no maps at all
            draw_run_figure(name, kwargs)

    def finish(self, fps: float = 4.0) -> Path | None:
        """Picture the last snapshot if it was skipped, write one GIF per field; returns the fbm GIF (or the
        first one, or None without frames)."""
        if self._pending is not None:
            self._dump(self._pending)
            self._pending = None
        if self._painter is not None:
            self.gifs = self._painter.finish(fps)
        elif self._workers:
            self.gifs = self._wait(fps)
        if not self.gifs:
            return None
        return self.gifs.get("fbm", next(iter(self.gifs.values())))

    def _wait(self, fps: float) -> dict[str, Path]:
        """Ask the background processes for the GIFs and wait for them to finish every picture."""
        workers, self._workers = self._workers, []
        gifs, errors = {}, []
        for worker in workers:
            kind, value = worker.finish(fps)
            if kind == "ok":
                gifs.update(value)
            else:
                errors.append(value)
        if errors:
            raise RuntimeError(f"drawing the pictures in {self.out_dir} failed:\n{errors[0]}")
        return {n: gifs[n] for n in self.names if n in gifs}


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
    from .maps import limits_from_data, make_gif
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
    from .maps import render_map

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


if __name__ == "__main__":
    _serve()
