"""The coupled remodelling simulation: the staggered loop of paper §2.6 and Appendix B
(docs/model.md §10-§11).

At t = 0 the mechanics (homogenised stiffness, normal-force centre, beam solution, strain energy
densities) is computed with the initial fbm and **habitual loads**: that is the reference
``Psi(r, 0)`` of eq. (mech-stimulus), kept for the whole run. The mechanics is then recomputed
every ``dt_mech`` and at every change of load or hormone, and the stimulus ``mu`` it gives is frozen
in between. Between two mechanics updates one integrator launch advances every RVE of every ensemble member
through all its substeps and returns the state at every output time on the way
(:meth:`~taichi_bone.integrators.CellIntegrator.advance_segments`; bit for bit one launch per output).

An *ensemble* runs K parameter sets (PTH, κ, λ, dt_mech, preset values, stimulus kind) on the same
section in the same kernel launches: the state is a flat list of K·n RVEs with a member index.

A run is a pure function of (parameters, scenario, section) to results: nothing here reads global
state beyond the Taichi runtime.
"""
from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from . import beam as beam_mod
from . import cells, fields, runtime, stimulus, treatments
from . import mineral as mineral_mod
from .case import Case
from .errors import BadInput
from .integrators import CellIntegrator
from .params import PRESET_NOTES, BoneParams, CellParams, HormoneParams, ModelParams, NumericsParams
from .timeline import Timeline, to_day, to_ticks

STATE_NAMES = ("OCp_pM", "OCa_pM", "OBp_pM", "OBa_pM", "fbm")


@dataclass
class Snapshot:
    """Node fields (K, n) and series (K,) at one time."""

    time_day: float
    fields: dict
    series: dict
    mechanics_update: bool


@dataclass(frozen=True)
class Densities:
    """The densities a clinic measures, of one state (docs/mineralisation.md §3).

    Attributes:
        tmd: (K, n) tissue mineral density (mg HA/cm³ of matrix).
        vbmd: (K, n) volumetric BMD of every RVE, fbm·TMD (mg HA/cm³).
        vbmd_section: (K,) the section's vBMD as QCT reports it, the mean over the initial cortex (mg HA/cm³).
        abmd: (K,) DXA-like areal BMD, projected along y (g/cm²).
        area_by_third: ``{third: (K,)}`` bone area Σ fbm·ΔA of the periosteal, middle and endocortical thirds of the
            initial cortex (mm²).
    """

    tmd: np.ndarray
    vbmd: np.ndarray
    vbmd_section: np.ndarray
    abmd: np.ndarray
    area_by_third: dict


@dataclass
class RunRecord:
    """What a run returns in memory (results files are written by the caller's ``on_snapshot``)."""

    times_day: np.ndarray                 # (T,)
    bone_area_mm2: np.ndarray             # (K, T)
    labels: list
    snapshots: list = field(default_factory=list)   # kept only with keep_fields=True
    wall_s: float = 0.0
    compile_s: float = 0.0
    n_rve: int = 0
    n_substeps: int = 0                   # substeps (ros4: accepted steps of the slowest RVE, summed over launches)
    rve_steps: int = 0                    # accepted steps summed over all RVEs (fixed schemes: n_rve·n_substeps)
    n_unstable_start: np.ndarray | None = None      # (K,) RVEs starting in the unstable band near fbm = 1
    n_unstable_entered: np.ndarray | None = None    # (K,) RVEs that entered that band (or reached fbm = 1 through it)

    def relative_area_change(self) -> np.ndarray:
        """(K, T) ``A(t)/A(0) - 1``."""
        return self.bone_area_mm2 / self.bone_area_mm2[:, :1] - 1.0

    def area_at(self, t_day: float) -> np.ndarray:
        i = int(np.argmin(np.abs(self.times_day - t_day)))
        if abs(self.times_day[i] - t_day) > 1e-6:
            raise KeyError(f"no snapshot at t = {t_day} d (have {self.times_day.tolist()})")
        return self.bone_area_mm2[:, i]


def instability_bands(p: ModelParams) -> tuple[tuple[float, float], ...]:
    """fbm intervals where the calibrated healthy steady state of ``p`` is linearly unstable (computed from the
    Jacobian by :func:`taichi_bone.cells.unstable_bands`; cached per parameter set). Paper preset:
    (0, 1.05e-3) and (0.9807, 1); docs/model.md §11."""
    return _bands(p.cells, p.bone, p.hormones.PTH_normal_pM, p.numerics.positivity_floor)


@functools.lru_cache(maxsize=64)
def _bands(cell_params: CellParams, bone: BoneParams, PTH_normal_pM: float, floor: float) -> tuple:
    # keyed on what the Jacobian at μ = 0 and normal PTH depends on (not κ, λ or the loads), so that the candidates
    # of a κ, λ or PTH calibration share one computation
    p = ModelParams(cells=cell_params, bone=bone, hormones=HormoneParams(PTH_normal_pM=PTH_normal_pM),
                    numerics=NumericsParams(positivity_floor=floor))
    return cells.unstable_bands(cells.pack_parameters(p, None, 0.0, 0.0))


class Simulation:
    """One ensemble run on one section.

    Args:
        case: what runs (:class:`~taichi_bone.case.Case`): the initial fbm field (model frame), the K parameter
            sets (sharing the integrator scheme and substep; every other value may differ), the load and PTH
            schedule, K labels for the results and the optional cap on the initial fbm (docs/model.md §11
            sensitivity run, e.g. 0.98), and its options: ``case.mineral`` also carries the mean mineral content
            of every RVE (a passive tracer of the cells' formation and resorption, docs/mineralisation.md) and
            reports the densities a clinic measures (the outputs of the ``mineral`` option of
            :mod:`taichi_bone.fields`; it changes no other output); ``case.mineral_stiffness`` also scales every
            RVE's bone matrix stiffness with its ash fraction relative to t = 0
            (:func:`taichi_bone.mineral.matrix_stiffness_scale`; the mechanics is then solved by the NumPy beam and
            the cells feel the mineral: experimental, docs/mineralisation.md §4).
    """

    #: the longest step (day) of the mineral tracer within an output interval (the rates are linear in between)
    MINERAL_STEP_DAY = 30.0

    def __init__(self, case: Case):
        runtime.current()     # the kernels run on the entry point's runtime; none started is one sentence
        self.case = case
        self.members = list(case.members)
        mineral, mineral_stiffness = case.mineral, case.mineral_stiffness
        self.K = len(self.members)
        section = case.section
        scenario = self.scenario = case.scenario
        self.labels = list(case.labels)
        fbm_cap = case.fbm_cap
        # a moving periosteum runs on the grid extended by its envelope band (docs/life-course.md); without it the
        # section and every array are as they always were
        self.front = None
        if scenario.apposition_mm_per_year > 0:
            from . import apposition
            reach = apposition.MAX_SPEED_FACTOR if scenario.apposition_gain > 0 else 1.0
            self.front = apposition.envelope(section, scenario.apposition_mm_per_year, scenario.duration_days,
                                             scenario.apposition_fbm, reach=reach)
            section = self.front.section
            #: distance (mm) the periosteum has travelled, its velocity (mm/day) and when it last moved (day): a
            #: velocity modulated by the mechanics (``apposition_gain``) is frozen between mechanics updates
            self.front_travelled_mm = 0.0
            self.front_speed_mm_per_day = self.front.rate_mm_per_day
            self._front_moved_day = 0.0
        self.section = section
        fbm0, self.y_mm, self.z_mm = section.nodes()
        if fbm_cap is not None:
            fbm0 = np.minimum(fbm0, fbm_cap)
        self.fbm0 = fbm0
        self.n = fbm0.size
        self.area_mm2 = section.area_element_mm2
        #: (n,) fraction of every node inside the periosteum (1 everywhere unless it moves)
        self.activity = np.ones(self.n) if self.front is None else self.front.activity(0.0)
        self.front_added_mm2 = np.zeros(self.K)   # bone area the moving periosteum has added, per member
        self.t_day = 0.0
        # Exact steady state of every RVE from its initial fbm, at normal PTH (docs/model.md §5.3).
        self.state = np.empty((self.K, self.n, 5))
        for k, p in enumerate(self.members):
            self.state[k] = cells.steady_state(fbm0, p)
        self.member_index = np.repeat(np.arange(self.K, dtype=np.int32), self.n)
        self._rows0 = [cells.pack_parameters(p) for p in self.members]   # for turnover: kres, kform
        self.mineral_stiffness = bool(mineral_stiffness)
        self.mineral_content: np.ndarray | None = None
        self._densities: tuple | None = None           # (t_day, Densities) of the last state asked for
        self._mineral_coeffs: tuple | None = None      # (K, 1) s_f k_form and s_f k_res
        if mineral:
            # every RVE starts at the steady content of its steady turnover (docs/mineralisation.md §2)
            self.mineral_content = mineral_mod.steady_content(*self._mineral_rates(self.state))
            self.mineral_content0 = self.mineral_content.copy()
            self._cortex0 = self.fbm0 >= mineral_mod.CORTEX_THRESHOLD
            self._thirds = mineral_mod.cortical_thirds(mineral_mod.cortical_depth(section, self.fbm0))
        # Reference SEDs: initial fbm, habitual loads (load factor 1) [P eq. mech-stimulus].
        self.psi0 = {}
        self._beam_solvers: dict = {}
        self.last_beam: list = [None] * self.K   # the beam solution of every member at its last mechanics update
        self.beam0 = []   # the reference beam solution of every member (t = 0, habitual loads)
        for k in range(self.K):
            sol = self._beam(k, load_factor=1.0, fbm=fbm0)
            self.beam0.append(sol)
            self.psi0[k] = {kind.name: getattr(sol, kind.sed).copy() for kind in stimulus.COUPLED}
            if self.front is not None:     # the band's reference is set when the periosteum reaches it
                for ref in self.psi0[k].values():
                    ref[self.activity == 0] = np.nan
        self.mu = np.zeros((self.K, self.n))          # the stimulus the cells feel (frozen per interval)
        # μ of every kind with a SED, whichever drives the cells (reported)
        self.mu_kinds = {kind.name: np.zeros((self.K, self.n)) for kind in stimulus.COUPLED}
        num = case.params.numerics     # shared by every member (the Case checks it)
        self.scheme = num.scheme
        self.dt_day = num.dt_day
        self.rtol = num.rtol
        # the adaptive scheme's step size per RVE is part of the state: each launch continues with the step the
        # previous one reached (saves the ramp-up from dt_day at every interval); snapshots store it for resume
        self.hstep = np.full(self.K * self.n, float(num.dt_day))
        self.n_substeps_done = 0
        self.rve_steps_done = 0
        self._integrator_cache: tuple | None = None   # (PTH levels and drug slots, their CellIntegrator)
        # the treatments' PK, solved once on the host; their PD slots change at the knots (docs/treatments.md §4)
        self.course = treatments.course(self.scenario.treatments, self.scenario.duration_days)
        self._entered = np.zeros((self.K, self.n), dtype=bool)
        self._resume_mechanics: dict = {}      # {tick: fields} of the last mechanics updates before a resume

    # ----------------------------------------------------------------------------------------- mechanics
    def _beam(self, k: int, load_factor: float, fbm: np.ndarray | None = None, mineral: np.ndarray | None = None):
        f = self.state[k, None, :, 4] if fbm is None else fbm[None, :]
        weight = None if self.front is None else self.activity
        if self.mineral_stiffness:       # the matrix stiffness of every node follows its mineral (NumPy beam)
            p = self.members[k]
            m = self.mineral_content[k] if mineral is None else mineral
            scale = mineral_mod.matrix_stiffness_scale(m, self.mineral_content0[k])
            return beam_mod.solve_beam_numpy(f, self.y_mm, self.z_mm, self.area_mm2, p.micro, p.loads, load_factor,
                                             matrix_scale=scale[None], weight=weight).member(0)
        if k not in self._beam_solvers:       # node checks and kernel buffers once per member
            p = self.members[k]
            self._beam_solvers[k] = beam_mod.BeamSolver(self.y_mm, self.z_mm, self.area_mm2, p.micro, p.loads)
        return self._beam_solvers[k].solve(f, load_factor, weight=weight).member(0)

    def update_mechanics(self, k: int) -> None:
        """Recompute stiffness, NC, beam, SEDs and the frozen stimulus of member ``k`` (docs/model.md §8-§9)."""
        p = self.members[k]
        load = self.scenario.load_at(self.t_day)
        sol = self._beam(k, load)
        self.last_beam[k] = sol
        if self.front is not None:
            self._set_arrival_reference(k, sol, load)
            if self.scenario.apposition_gain > 0:
                self._modulate_velocity(sol)
        for kind in stimulus.COUPLED:
            self.mu_kinds[kind.name][k] = stimulus.stimulus_mu(getattr(sol, kind.sed), self.psi0[k][kind.name],
                                                               p.stimulus.K_GPa)
        self.mu[k] = self.mu_kinds[p.stimulus.kind][k] if stimulus.KINDS[p.stimulus.kind].couples else 0.0
        if self.front is not None:    # nodes without a reference (not reached, or reached at zero load) feel nothing
            unset = np.isnan(next(iter(self.psi0[k].values())))
            self.mu[k][unset] = 0.0
            for kind in stimulus.COUPLED:
                self.mu_kinds[kind.name][k][unset] = 0.0

    # ----------------------------------------------------------------------------------------- periosteum
    def _set_arrival_reference(self, k: int, sol, load: float) -> None:
        """The reference SED of nodes the periosteum reached since member k's last update: their SED now, scaled
        to habitual loads (Ψ ∝ load² in the linear beam), so new bone starts at μ = 0 under habitual loads. At zero
        load the SED carries no information: the nodes keep no reference, and feel no stimulus, until the first
        update under a load sets it the same way (docs/life-course.md)."""
        if not load > 0:
            return
        scale = 1.0 / load**2
        for kind in stimulus.COUPLED:
            ref = self.psi0[k][kind.name]
            new = np.isnan(ref) & (self.activity > 0)
            ref[new] = getattr(sol, kind.sed)[new] * scale

    def _modulate_velocity(self, sol) -> None:
        """The velocity of the periosteum until the next mechanics update (one member: :class:`~taichi_bone.case.Case`
        refuses more), ``v = v0·clamp(1 + k(Ψ_p/Ψ_p,ref − 1), 0, MAX_SPEED_FACTOR)`` with Ψ_p the SED summed over the
        periosteal nodes that have a reference and Ψ_p,ref their reference SED (the stimulus's SED; micro when the
        cells feel none). Habitual loads on the initial section give v0; without periosteal references, v0."""
        from .apposition import MAX_SPEED_FACTOR
        kind = stimulus.KINDS[self.members[0].stimulus.kind]
        kind = kind if kind.couples else stimulus.KINDS["micro"]
        ref = self.psi0[0][kind.name]
        surface = self.front.surface(self.front_travelled_mm) & np.isfinite(ref)
        ratio = float(getattr(sol, kind.sed)[surface].sum() / ref[surface].sum()) if surface.any() else 1.0
        factor = min(max(1.0 + self.scenario.apposition_gain * (ratio - 1.0), 0.0), MAX_SPEED_FACTOR)
        self.front_speed_mm_per_day = self.front.rate_mm_per_day * factor

    def move_periosteum(self) -> None:
        """Move the periosteum to ``t_day``: nodes it reaches start with new bone and their cells at the steady
        state of that fbm (docs/model.md §5.3), and the newly covered part of a node brings its bone,
        ``d(h·fbm) = fbm_new·dh`` (the front's source term), so the bone added is ``Σ fbm_new Δh ΔA``."""
        if self.front is None:
            return
        old = self.activity
        if self.scenario.apposition_gain > 0:     # the distance travelled at each interval's velocity
            self.front_travelled_mm += self.front_speed_mm_per_day * (self.t_day - self._front_moved_day)
            self._front_moved_day = self.t_day
            new = self.front.activity_travelled(self.front_travelled_mm)
        else:
            new = self.front.activity(self.t_day)
        grown = new > old
        if not grown.any():
            return
        f_new = self.front.fbm_new
        arrived = grown & (old == 0)
        for k, p in enumerate(self.members):
            st = self.state[k]
            if arrived.any():
                st[arrived] = cells.steady_state(np.full(int(arrived.sum()), f_new), p)
            mixing = grown & ~arrived
            st[mixing, 4] = (old[mixing] * st[mixing, 4] + (new[mixing] - old[mixing]) * f_new) / new[mixing]
            self.front_added_mm2[k] += float(((new - old)[grown]).sum()) * f_new * self.area_mm2
        self.activity = new

    # ----------------------------------------------------------------------------------------- schedule
    def timeline(self, extra_times: Sequence[float] = (), start_day: float = 0.0) -> Timeline:
        """The run's event times (:class:`~taichi_bone.timeline.Timeline`): snapshots every output interval, at the
        end and at ``extra_times``; every member's mechanics at t = 0, every dt_mech and every load/hormone change
        (docs/model.md §10.1, §11); the drugs' PK knots; from ``start_day`` (a resumed run) on."""
        tl = Timeline.of_run(self.scenario.duration_days, self.scenario.output_every_days,
                             [p.numerics.dt_mech_day for p in self.members], self.scenario.change_times(),
                             self.course.knots_day, extra_times)
        return tl.resumed_from(start_day)

    def mechanics_times(self, k: int) -> np.ndarray:
        """(N,) the days of member k's mechanics updates (:meth:`timeline`)."""
        return to_day(np.array(sorted(self.timeline().mechanics[k]), dtype=np.int64))

    def last_mechanics_days(self, t_day: float) -> list[float]:
        """Each member's last mechanics update at or before ``t_day`` (day)."""
        tl = self.timeline()
        return [to_day(tl.last_mechanics(to_ticks(t_day), k)) for k in range(self.K)]

    def knot_times(self) -> np.ndarray:
        """Times (day, > 0, < duration) where a drug's PD slot changes (:func:`taichi_bone.treatments.course`): the
        integrator launches end there, the mechanics is not recomputed and no snapshot is written."""
        return to_day(np.array(sorted(self.timeline().knots), dtype=np.int64))

    def _integrator(self) -> CellIntegrator:
        """The cell integrator for the PTH levels at ``t_day``, its rows without drug (packed rows and checks once per
        PTH level; only the current one is kept). The drugs' slots travel per span (:meth:`_rows_at`)."""
        pth = tuple(float(self.scenario.pth_at(self.t_day, p)) for p in self.members)
        if self._integrator_cache is None or self._integrator_cache[0] != pth:   # the current level only
            rows = [cells.pack_parameters(p, PTH_pM=pth_k, kappa_pM_per_day=p.stimulus.kappa_pM_per_day,
                                          lambda_=p.stimulus.lambda_ if stimulus.KINDS[p.stimulus.kind].couples
                                          else 0.0)
                    for p, pth_k in zip(self.members, pth)]
            self._integrator_cache = (pth, CellIntegrator(np.stack(rows), self.scheme, rtol=self.rtol))
        return self._integrator_cache[1]

    def _rows_at(self, base: np.ndarray, t_day: float) -> np.ndarray:
        """(K, P) ``base`` rows with every drug's PD slots on the knot interval holding ``t_day``."""
        rows = base.copy()
        for k, p in enumerate(self.members):       # the drugs' action on each member, scaled by its own χ or E_max
            for name, v in self.course.slots_at(t_day, p).items():
                rows[k, cells.PACK_INDEX[name]] = v
        return rows

    def packed_rows(self) -> np.ndarray:
        """(K, P) the packed parameter rows the cells integrate with now (PTH and drug slots at ``t_day``)."""
        return self._rows_at(self._integrator().params, self.t_day)

    def free_rankl_pM(self) -> np.ndarray:
        """(K, n) free RANKL [pM] of the current state, drug sink included (docs/model.md §2, docs/treatments.md §2)."""
        rows = self.packed_rows()
        return np.stack([cells.signalling(self.state[k], self.mu[k], rows[k])["RANKL"] for k in range(self.K)])

    # ----------------------------------------------------------------------------------------- output
    def bone_area_mm2(self) -> np.ndarray:
        """(K,) total bone area ``Σ fbm ΔA`` over the sub-periosteal domain, marrow included [P §2.7]; with a moving
        periosteum each node counts its active part, ``Σ h fbm ΔA``."""
        if self.front is not None:
            return (self.state[:, :, 4] * self.activity).sum(axis=1) * self.area_mm2
        return self.state[:, :, 4].sum(axis=1) * self.area_mm2

    def initial_fbm(self) -> np.ndarray:
        """(n,) the initial fbm of the nodes, NaN at the band nodes of a moving periosteum (at t = 0 they hold no
        bone: their state is a placeholder until the front reaches them)."""
        return self.fbm0 if self.front is None else np.where(self.front.initial, self.fbm0, np.nan)

    def turnover_rate(self) -> np.ndarray:
        """(K, n) turnover rate χ_BV [1/day] of the current state (without s_f; docs/model.md §4)."""
        return np.stack([cells.turnover_rate(self.state[k], self._rows0[k]) for k in range(self.K)])

    def snapshot(self, mechanics_update: bool) -> Snapshot:
        """The output fields and series of the current state (registry :mod:`taichi_bone.fields`: the entries this
        run writes, :func:`taichi_bone.fields.written`), as copies."""
        f = {spec.name: spec.of(self) for spec in fields.written(fields.NODE_FIELDS, self)}
        s = {spec.name: spec.of(self) for spec in fields.written(fields.SERIES_FIELDS, self)}
        return Snapshot(self.t_day, f, s, mechanics_update)

    # ----------------------------------------------------------------------------------------- mineral
    def _mineral_drivers(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(fbm, F, R), each (K, n), of a state (K, n, 5): the formation F = s_f k_form OBa and resorption
        R = s_f k_res OCa that drive the mineral content (bone volume per RVE volume per day; docs/model.md §4)."""
        if self._mineral_coeffs is None:
            rows = np.stack(self._rows0)
            self._mineral_coeffs = ((rows[:, cells.I.s_f] * rows[:, cells.I.kform])[:, None],
                                    (rows[:, cells.I.s_f] * rows[:, cells.I.kres])[:, None])
        kf, kr = self._mineral_coeffs
        return state[..., 4], kf * state[..., 3], kr * state[..., 1]

    def _mineral_rates(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(nu, rho) (K, n) of the mean-field mineral equation for a state (K, n, 5)
        (:func:`taichi_bone.mineral.rates`)."""
        return mineral_mod.rates(*self._mineral_drivers(state))

    def _advance_mineral(self, before: np.ndarray, after: np.ndarray, span_day: float) -> None:
        """Advance the mineral content over one output span, the cell state going from ``before`` to ``after``
        (K, n, 5): fbm and the formation and resorption rates are taken linear in time in between, in steps of at
        most :attr:`MINERAL_STEP_DAY`, each solved exactly with its midpoint values."""
        if span_day <= 0:
            return
        n_steps = max(1, math.ceil(span_day / self.MINERAL_STEP_DAY))
        h = span_day / n_steps
        start, end = self._mineral_drivers(before), self._mineral_drivers(after)
        w = ((np.arange(n_steps) + 0.5) / n_steps)[:, None, None]     # the steps' midpoints, (S, 1, 1)
        nu, rho = mineral_mod.rates(*((1 - w) * a + w * b for a, b in zip(start, end)))
        self.mineral_content = mineral_mod.advance_content_steps(self.mineral_content, nu, rho, h)

    def densities(self) -> Densities:
        """The densities of the current state (:class:`Densities`; needs the ``mineral`` option)."""
        if self.mineral_content is None:
            raise BadInput("the densities need the mineral content: run the simulation with mineral=True "
                           "([run] mineral = true)")
        if self._densities is None or self._densities[0] != self.t_day:
            fbm, m = self.state[:, :, 4], self.mineral_content
            tmd = mineral_mod.tissue_mineral_density_mg_cm3(m)
            d = Densities(tmd=tmd, vbmd=fbm * tmd,
                          vbmd_section=mineral_mod.section_vbmd_mg_cm3(fbm, m, self._cortex0),
                          abmd=mineral_mod.areal_bmd_g_cm2(self.section, fbm, m, axis="y"),
                          area_by_third={k: fbm[:, sel].sum(axis=1) * self.area_mm2
                                         for k, sel in self._thirds.items()})
            self._densities = (self.t_day, d)
        d = self._densities[1]
        return Densities(d.tmd.copy(), d.vbmd.copy(), d.vbmd_section.copy(), d.abmd.copy(),
                         {k: v.copy() for k, v in d.area_by_third.items()})

    def _count_entered(self) -> None:
        # RVEs inside an unstable band near 1 now (or through it, on fbm = 1) that did not start there (docs/model.md
        # §11): a treatment that pushes fbm up can carry RVEs into the paper preset's band fbm > 0.9807
        for k, p in enumerate(self.members):
            for lo, hi in (b for b in instability_bands(p) if b[0] >= 0.5):
                f = self.state[k, :, 4]
                self._entered[k] |= (f > lo) & (f <= hi) & ~((self.fbm0 > lo) & (self.fbm0 <= hi))

    def n_unstable_entered(self) -> np.ndarray:
        """(K,) RVEs that entered an unstable band near 1 during the run, or reached fbm = 1 through it (checked at
        every snapshot)."""
        return self._entered.sum(axis=1)

    def _n_in_bands(self, high: bool) -> np.ndarray:
        out = []
        for p in self.members:
            bands = [b for b in instability_bands(p) if (b[0] >= 0.5) == high]
            out.append(int(sum(((self.fbm0 > lo) & (self.fbm0 < hi)).sum() for lo, hi in bands)))
        return np.array(out)

    def n_unstable_start(self) -> np.ndarray:
        """(K,) RVEs that start in an unstable band near 1 (:func:`instability_bands`; docs/model.md §11)."""
        return self._n_in_bands(high=True)

    def n_unstable_low_start(self) -> np.ndarray:
        """(K,) RVEs starting in an unstable band near 0 (paper preset 0 < fbm < ~1e-3: the dome's infinite slope)."""
        return self._n_in_bands(high=False)

    # ----------------------------------------------------------------------------------------- loop
    def run(self, on_snapshot: Callable[[Snapshot], None] | None = None, keep_fields: bool = False,
            progress: Callable[[float, float], None] | None = None, extra_times: Sequence[float] = (),
            start_day: float = 0.0) -> RunRecord:
        """Advance the ensemble to the end of the scenario.

        Args:
            on_snapshot: called with every :class:`Snapshot` as it is produced (write results there).
            keep_fields: also keep all snapshots in the returned record.
            progress: called as ``progress(t_day, duration_days)`` after each interval.
            extra_times: additional snapshot times (days).
            start_day: resume from this time (state, mu and psi0 must have been restored by the caller).
        """
        t_wall = time.perf_counter()
        tl = self.timeline(extra_times, start_day)
        times, areas, snaps = [], [], []
        compile_s = None
        for window in tl.launches(self._max_spans()):
            days = [to_day(t) for t in window]
            states = None
            if window[0] != tl.start:
                # one launch up to the next mechanics update (of any member), through every output time before it
                t0 = time.perf_counter()
                states, hsteps = self._advance_to(days)
                if compile_s is None:
                    compile_s = time.perf_counter() - t0  # first launch includes the JIT compilation
            for s, (t, day) in enumerate(zip(window, days)):
                if states is not None:
                    if self.mineral_content is not None:
                        self._advance_mineral(self.state.copy(), states[s].reshape(self.state.shape), day - self.t_day)
                    self.state.reshape(-1, 5)[:] = states[s]
                    self.hstep[:] = hsteps[s]
                    self.t_day = day
                if not tl.is_snapshot(t):      # a PK knot only: the state moves on, nothing is written
                    continue
                snap = self._event(t, tl)
                self._count_entered()
                times.append(day)
                areas.append(snap.series["bone_area_mm2"])
                if on_snapshot is not None:
                    on_snapshot(snap)
                if keep_fields:
                    snaps.append(snap)
                if progress is not None:
                    progress(day, self.scenario.duration_days)
        compile_s = compile_s or 0.0
        return RunRecord(times_day=np.asarray(times), bone_area_mm2=np.stack(areas, axis=1), labels=self.labels,
                         snapshots=snaps, wall_s=time.perf_counter() - t_wall, compile_s=compile_s,
                         n_rve=self.K * self.n, n_substeps=self.n_substeps_done,
                         rve_steps=self.rve_steps_done,
                         n_unstable_start=self.n_unstable_start(), n_unstable_entered=self.n_unstable_entered())

    #: the output states of one launch are held in memory: at most this many bytes (more output times per mechanics
    #: interval are split over several launches)
    MAX_LAUNCH_OUTPUT_BYTES = 1 << 27

    def _max_spans(self) -> int:
        return max(1, self.MAX_LAUNCH_OUTPUT_BYTES // (self.K * self.n * 5 * 8))

    def _advance_to(self, window: Sequence[float]):
        """Advance every RVE from ``t_day`` through the output times ``window`` in one integrator launch (μ and the
        parameters frozen): the states ``(S, K·n, 5)`` and step sizes ``(S, K·n)`` at those times."""
        starts = np.concatenate([[self.t_day], window])
        spans = np.diff(starts)
        integ = self._integrator()
        hstep = self.hstep.copy()
        mu = self.mu.reshape(-1)
        if not np.isfinite(mu).all():
            raise BadInput("the mechanical stimulus mu is non-finite; check the loads and the stimulus parameters "
                           "(stimulus.K_GPa) of every member")
        # under a drug every span carries its rows (the slots change at the knots inside the launch): one launch per
        # mechanics interval instead of one per knot, bit for bit the same arithmetic
        rows = rates = None
        if self.course.knots_day.size:
            # a piecewise linear sink: the adaptive scheme takes its value at each span's start and its slope, a fixed
            # scheme its mean, the value at the span's midpoint
            ramp = bool(self.course.rates) and integ.adaptive
            at = starts[:-1] if ramp or not self.course.rates else starts[:-1] + 0.5 * spans
            rows = np.stack([self._rows_at(integ.params, float(t)) for t in at])
            if ramp:
                rates = np.array([[self.course.rates_at(float(t), p)["rankl_sink"] for p in self.members]
                                  for t in at])
        states = integ.advance_segments(self.state.reshape(-1, 5), mu, self.member_index, spans, self.dt_day,
                                        hstep=hstep, segment_params=rows, segment_rates=rates)
        # steps of the slowest RVE in each output span (the critical path; the substeps of a fixed scheme) and of all
        accepted = integ.last_segment_steps[:, :, 0]
        if accepted.size:
            self.n_substeps_done += int(accepted.max(axis=1).sum())
            self.rve_steps_done += int(accepted.sum())
        return states, integ.last_hsteps

    def _event(self, t: int, tl: Timeline) -> Snapshot:
        """At an output or mechanics time (tick ``t`` of ``tl``): update the mechanics of the members due, then the
        snapshot."""
        # the front moves where a launch ends: at mechanics updates and at the end of the run
        if self.front is not None and t > tl.start and (tl.is_mechanics(t) or t == tl.end):
            self.move_periosteum()
        due = tl.due(t)
        for k in due:
            self.update_mechanics(k)
        if tl.is_restored(t):
            # resumed: refresh the diagnostic beam fields without changing the restored frozen stimulus
            self.last_beam = [self._resumed_beam(k, tl) for k in range(self.K)]
        return self.snapshot(bool(due))

    def _resumed_beam(self, k: int, tl: Timeline):
        """Member ``k``'s beam solution when the run resumes at ``tl.start``: that of its last mechanics update,
        from the snapshot written then (:meth:`restore`), as the uninterrupted run still holds it; the state at the
        start when that update was there or its snapshot is not given."""
        t_m = tl.last_mechanics(tl.start, k)
        snap = self._resume_mechanics.get(t_m)
        if t_m == tl.start or snap is None:
            return self._beam(k, self.scenario.load_at(self.t_day))
        mineral = snap.get("mineral_content")
        return self._beam(k, self.scenario.load_at(to_day(t_m)), fbm=np.asarray(snap["fbm"][k], dtype=np.float64),
                          mineral=None if mineral is None else np.asarray(mineral[k], dtype=np.float64))

    def restore(self, t_day: float, fields: dict, mechanics_fields: dict | None = None) -> None:
        """Restore the state of a written snapshot (resume). ``fields`` holds (K, n) node arrays;
        ``mechanics_fields`` ``{day: fields}`` the snapshots at the members' last mechanics updates before
        ``t_day`` (:meth:`last_mechanics_days`), whose beam solutions the resumed run's beam fields are."""
        self._resume_mechanics = {to_ticks(d): f for d, f in (mechanics_fields or {}).items()}
        if self.front is not None:
            raise BadInput("a run with a moving periosteum cannot be resumed (the front's references are not stored); "
                           "run it again without --resume")
        for i, name in enumerate(STATE_NAMES):
            self.state[:, :, i] = fields[name]
        self.mu[:] = fields["mu"]
        for kind in self.mu_kinds:
            if f"mu_{kind}" in fields:
                self.mu_kinds[kind][:] = fields[f"mu_{kind}"]
        if "h_day" in fields:     # files written before the step size was stored restart from dt_day
            self.hstep[:] = np.asarray(fields["h_day"], dtype=np.float64).reshape(-1)
        if self.mineral_content is not None:
            if "mineral_content" not in fields:
                raise BadInput("the results file holds no mineral content to resume from; resume without "
                               "[run] mineral, or start the run again with it")
            self.mineral_content = np.asarray(fields["mineral_content"], dtype=np.float64).copy()
        self.t_day = float(t_day)
        self._densities = None

    def describe(self) -> dict:
        """Metadata written with results: the preset (and its caveat) of every member."""
        presets = sorted({p.preset for p in self.members})
        return {"presets": presets, "preset_notes": {name: PRESET_NOTES.get(name, "") for name in presets},
                "scenario": self.scenario.to_dict(), "labels": self.labels, "n_rve_per_member": self.n,
                "spacing_mm": self.section.spacing_mm}
