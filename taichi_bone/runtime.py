"""Taichi initialisation: the one place that calls ``ti.init``.

Entry points (the CLI, scripts, ``tests/conftest.py``) call :func:`init` once per process. The
library itself never initialises Taichi, and nothing happens at import. After ``ti.reset()`` or a
second ``ti.init()`` old kernels crash Python (TAICHI_NOTES), so :func:`init` refuses to
re-initialise with different settings and is a no-op with the same ones.
"""
from __future__ import annotations

import os
import warnings
from contextlib import contextmanager
from dataclasses import asdict, dataclass

from .errors import BadInput

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")


@dataclass(frozen=True)
class RuntimeInfo:
    """What :func:`init` set up; saved with every result."""

    arch: str          # "cpu" or "cuda": what actually runs
    requested_arch: str
    precision: str     # "f64" or "f32": Taichi's default float type for kernel arithmetic
    threads: int | None
    debug: bool
    taichi_version: str

    def to_dict(self) -> dict:
        return asdict(self)


_current: RuntimeInfo | None = None


_blas_controller = None


@contextmanager
def single_threaded_blas():
    """Run the block (or, as a decorator, the function) with NumPy's and SciPy's BLAS on one thread.

    The simulation's NumPy work between kernel launches (beam theory, micromechanics, snapshots) is small;
    with a multi-threaded OpenBLAS, its worker threads keep spinning for a while after every call and take a
    core away from the next Taichi launch (measured: the 0.8 mm section's cell kernel ran at one-thread speed,
    369 vs 263 ns per RVE-step). ``threadpoolctl`` sets and restores the limit; results are unchanged.
    """
    global _blas_controller
    from threadpoolctl import ThreadpoolController
    if _blas_controller is None:
        import numpy  # noqa: F401  (load the BLAS libraries before the controller looks for them)
        import scipy.linalg  # noqa: F401
        _blas_controller = ThreadpoolController()
    with _blas_controller.limit(limits=1, user_api="blas"):
        yield


def _import_taichi():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # locale.getdefaultlocale in taichi 1.7.4
        import taichi as ti
    return ti


def init(arch: str = "cpu", precision: str = "f64", threads: int | None = None, debug: bool = False,
         offline_cache: bool = True) -> RuntimeInfo:
    """Initialise Taichi once for this process.

    Args:
        arch: ``"cpu"``, ``"cuda"`` or ``"auto"`` (CUDA when available, otherwise a clean fallback to CPU).
            ``ti.gpu`` is never requested: it probes OpenGL and segfaults on machines without a GPU.
        precision: ``"f64"`` (the reference, default) or ``"f32"``.
        threads: CPU threads (``None``: all cores).
        debug: bounds-checked field access (slow).
        offline_cache: reuse compiled kernels between processes.

    Returns:
        The :class:`RuntimeInfo` of the running backend.
    """
    global _current
    if arch not in ("cpu", "cuda", "auto"):
        raise BadInput(f"unknown arch {arch!r}; use 'cpu', 'cuda' or 'auto'")
    if precision not in ("f64", "f32"):
        raise BadInput(f"unknown precision {precision!r}; use 'f64' or 'f32'")
    if _current is not None:
        same = (_current.requested_arch == arch and _current.precision == precision
                and _current.threads == threads and _current.debug == debug)
        if same or (arch == "auto" and _current.requested_arch in ("cpu", "cuda") and _current.precision == precision):
            return _current
        raise RuntimeError(f"Taichi is already initialised as {_current}; a process can initialise it only once "
                           "(re-initialising invalidates compiled kernels). Start a new process.")
    ti = _import_taichi()
    fp = ti.f64 if precision == "f64" else ti.f32
    kwargs = dict(default_fp=fp, default_ip=ti.i32, fast_math=False, debug=debug,
                  offline_cache=offline_cache, log_level=ti.WARN, random_seed=0)
    if threads is not None:
        kwargs["cpu_max_num_threads"] = int(threads)
    actual = "cpu"
    import contextlib
    import io
    with contextlib.redirect_stdout(io.StringIO()):  # the "[Taichi] Starting on arch=..." line is a plain print
        if arch in ("cuda", "auto"):
            try:
                ti.init(arch=ti.cuda, **kwargs)
                actual = "cuda" if ti.lang.impl.current_cfg().arch == ti.cuda else "cpu"
            except Exception:
                if arch == "cuda":
                    raise BadInput("CUDA was requested but is not available on this machine; "
                                   "use --arch cpu or auto") from None
                actual = None
            if actual == "cpu" and arch == "cuda":
                raise BadInput("CUDA was requested but Taichi fell back to the CPU; use --arch cpu or auto")
            if actual is None:
                ti.reset()
                ti.init(arch=ti.cpu, **kwargs)
                actual = "cpu"
        else:
            ti.init(arch=ti.cpu, **kwargs)
    ver = ti.__version__
    _current = RuntimeInfo(arch=actual, requested_arch=arch, precision=precision, threads=threads, debug=debug,
                           taichi_version=".".join(map(str, ver)) if isinstance(ver, tuple) else str(ver))
    return _current


def current() -> RuntimeInfo:
    """The active runtime; raises if :func:`init` has not been called."""
    if _current is None:
        raise RuntimeError("Taichi is not initialised: call taichi_bone.runtime.init() first "
                           "(the command line and tests do this for you)")
    return _current


def is_initialised() -> bool:


    """Whether :func:`init` has run in this process."""
    return _current is not None


def ensure(arch: str = "cpu", precision: str = "f64") -> RuntimeInfo:
    """Initialise with the given settings unless already initialised (then return what runs)."""
    return _current if _current is not None else init(arch=arch, precision=precision)
