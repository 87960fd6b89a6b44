"""Deregulation scenarios as data: piecewise-constant schedules of load factor and PTH over time
(paper §2.7, §3; docs/model.md §10.1), continuous load ramps and a decline of activity with age
(docs/life-course.md).

A schedule is a tuple of ``(t_start_day, value)`` pieces sorted by time, the first at t = 0. PTH
values may be numbers (pM) or the symbols ``"normal"`` / ``"osteoporosis"``, resolved per
ensemble member against its :class:`~taichi_bone.params.HormoneParams` (so a PTH calibration can
run K candidate values of P_PTH^OP in one ensemble).

The load the section carries is the ``load_factor`` step times every ramp factor and the activity factor
(:meth:`Scenario.load_continuous`). The simulation freezes the stimulus between mechanics updates, so a
continuous load enters it as pieces (:meth:`Scenario.load_schedule`): the curve is sampled every
``load_step_days`` and a new piece, with a mechanics update, starts only where the load has moved by more than
``load_tolerance`` since the current piece began; each piece carries the curve's value at its midpoint.
Without ramps and activity the pieces are ``load_factor`` itself, so those runs are unchanged.
"""
from __future__ import annotations

import inspect
import json
import math
from dataclasses import asdict, dataclass

from .errors import BadInput
from .params import ModelParams
from .timeline import every, to_ticks
from .treatments import Treatment
from .treatments.registry import check_one_patient
from .units import DAYS_PER_YEAR

PTH_SYMBOLS = ("normal", "osteoporosis")

#: shortest scenario (day): a thousand ticks of the simulation's event times (:data:`taichi_bone.timeline.TICK_DAY`)
MIN_DURATION_DAYS = 1e-6

#: default spacing (days) at which a continuous load (ramps, activity) is sampled: a quarter of a year
LOAD_STEP_DAYS = DAYS_PER_YEAR / 4
#: default change of the load (in habitual loads) that starts a new piece, so a mechanics update: 1 %, a step of
#: about 2 % in the strain energy density (Ψ ∝ load²), well inside the band the feedback resolves
LOAD_TOLERANCE = 0.01
#: the shapes of a load ramp from 1 to ``to``: ``1 + (to - 1) x`` and ``to**x``, x the fraction of the ramp done
RAMP_SHAPES = ("linear", "exponential")
#: the largest decline of activity accepted, per year (the published declines of the equivalent load after 60
#: are 0.5-2.5 %/yr; docs/life-course.md)
MAX_ACTIVITY_RATE_PER_YEAR = 0.1

#: default normal velocity of the periosteum of the life-course scenarios (mm/year): Riggs et al. (2004, J Bone
#: Miner Res 19:1945) report about +15 % of bone area over adult life; over 70 years on a 13.5 mm radius that is
#: (1.15^½ − 1)·13.5 mm / 70 yr ≈ 0.014 mm/yr (docs/life-course.md)
APPOSITION_MM_PER_YEAR = 0.014
#: the largest velocity accepted (mm/year): the early post-menopausal periosteal expansion of the distal radius,
#: +0.7 %/yr of a diameter (Ahlborg et al. 2003, N Engl J Med 349:327), is 0.07-0.1 mm/yr
MAX_APPOSITION_MM_PER_YEAR = 0.1
#: fbm of new periosteal bone: primary lamellar bone with the intracortical porosity of the young femoral
#: mid-shaft, 4-6 % (Feik, Thomas & Clement 1997, J Anat 191:407)
NEW_BONE_FBM = 0.95
#: the largest gain of the periosteal velocity on the periosteal strain energy density accepted (docs/life-course.md)
MAX_APPOSITION_GAIN = 10.0


def _check_schedule(name: str, pieces, numeric_ok=True, symbols=()) -> tuple:
    if not pieces:
        raise BadInput(f"scenario schedule {name!r} is empty; give at least [[0, value]]")
    out = []
    for piece in pieces:
        if len(piece) != 2:
            raise BadInput(f"scenario schedule {name!r}: each piece must be [t_start_day, value], got {piece!r}")
        t, v = float(piece[0]), piece[1]
        if not math.isfinite(t) or t < 0:
            raise BadInput(f"scenario schedule {name!r}: start time {t!r} must be a finite number of days >= 0")
        if isinstance(v, str):
            if v not in symbols:
                raise BadInput(f"scenario schedule {name!r}: unknown value {v!r}; use a number"
                               + (f" or one of {list(symbols)}" if symbols else ""))
        else:
            v = float(v)
            if not math.isfinite(v) or v < 0:
                raise BadInput(f"scenario schedule {name!r}: value {v!r} must be a finite number >= 0")
        out.append((t, v))
    times = [t for t, _ in out]
    if times[0] != 0.0:
        raise BadInput(f"scenario schedule {name!r} must start at t = 0 (got {times[0]} days)")
    if any(b <= a for a, b in zip(times, times[1:])):
        raise BadInput(f"scenario schedule {name!r}: start times must be strictly increasing, got {times}; sort the pieces by time")
    return tuple(out)


def value_at(schedule: tuple, t_day: float):
    """The value of a piecewise-constant schedule at time ``t_day`` (right-continuous)."""
    v = schedule[0][1]
    now = to_ticks(t_day)
    for t, val in schedule:
        if to_ticks(t) <= now:                 # at the resolution of the simulation's event times
            v = val
        else:
            break
    return v


@dataclass(frozen=True)
class Scenario:
    """A simulated history.

    Attributes:
        name: label written with the results.
        duration_days: simulated time (days).
        PTH_pM: schedule of PTH (pM, or ``"normal"``/``"osteoporosis"``).
        load_factor: schedule of the factor on the axial force and bending moment (1 = habitual loads).
        output_every_days: snapshot interval for results (mechanics updates are always written too).
        description: one line for captions and the README.
        treatments: drugs given on schedules (:class:`~taichi_bone.treatments.Treatment`; docs/treatments.md);
            every dose must fall inside the scenario.
        load_ramps: continuous factors on the load, each ``(start_day, end_day, to, shape)``: 1 until
            ``start_day``, then along ``shape`` (:data:`RAMP_SHAPES`) to ``to`` at ``end_day``, ``to`` after.
        activity: ``(start_day, rate_per_year)`` or ``()``: the decline of habitual activity with age, a factor
            ``(1 - rate)**((t - start_day) / 365)`` on the load from ``start_day`` on (a TOML table with
            ``start_day`` or ``start_age_years``, and ``rate_per_year``).
        load_step_days: sampling of a continuous load (days, :data:`LOAD_STEP_DAYS`).
        load_tolerance: change of the load that starts a new piece (habitual loads, :data:`LOAD_TOLERANCE`).
        age_at_start_years: the age at day 0 (years), or ``None``; the results then record the age.
        apposition_mm_per_year: normal velocity of the periosteum (mm/year; 0: fixed, as in the paper;
            :mod:`taichi_bone.apposition`).
        apposition_fbm: fbm of the bone the periosteum adds.
        apposition_gain: k of the mechanical modulation of the periosteal velocity,
            ``v = v0·clamp(1 + k(Ψ_p/Ψ_p,ref − 1), 0, 3)`` with Ψ_p the mean SED of the periosteal nodes and
            Ψ_p,ref their reference (0: the velocity is v0, unmodulated; docs/life-course.md).
    """

    name: str
    duration_days: float
    PTH_pM: tuple = ((0.0, "normal"),)
    load_factor: tuple = ((0.0, 1.0),)
    output_every_days: float = DAYS_PER_YEAR
    description: str = ""
    treatments: tuple = ()
    load_ramps: tuple = ()
    activity: tuple = ()
    load_step_days: float = LOAD_STEP_DAYS
    load_tolerance: float = LOAD_TOLERANCE
    age_at_start_years: float | None = None
    apposition_mm_per_year: float = 0.0
    apposition_fbm: float = NEW_BONE_FBM
    apposition_gain: float = 0.0

    def __post_init__(self):
        if not (math.isfinite(self.duration_days) and self.duration_days >= MIN_DURATION_DAYS):
            raise BadInput(f"scenario duration must be a positive number of days (at least {MIN_DURATION_DAYS:g}), "
                           f"got {self.duration_days!r}")
        if not (math.isfinite(self.output_every_days) and self.output_every_days > 0):
            raise BadInput(f"output_every_days must be positive, got {self.output_every_days!r}")
        object.__setattr__(self, "PTH_pM", _check_schedule("PTH_pM", self.PTH_pM, symbols=PTH_SYMBOLS))
        object.__setattr__(self, "load_factor", _check_schedule("load_factor", self.load_factor))
        if not isinstance(self.treatments, (list, tuple)):
            raise BadInput(f"scenario treatments must be a list of treatment tables, got {self.treatments!r}")
        trs = tuple(Treatment.from_dict(t) for t in self.treatments)
        for tr in trs:
            tr.check_within(self.duration_days)
        check_one_patient(trs)
        object.__setattr__(self, "treatments", trs)
        self._check_continuous_load()
        object.__setattr__(self, "_load_pieces", self._expand_load())

    def _check_continuous_load(self) -> None:
        age0 = self.age_at_start_years
        if age0 is not None:
            age0 = float(age0)
            if not (math.isfinite(age0) and 0 <= age0 <= 120):
                raise BadInput(f"age_at_start_years must be an age between 0 and 120 years, got {age0!r}")
            object.__setattr__(self, "age_at_start_years", age0)
        if not (math.isfinite(self.load_step_days) and self.load_step_days > 0):
            raise BadInput(f"load_step_days must be a positive number of days, got {self.load_step_days!r}")
        if not (math.isfinite(self.load_tolerance) and 0 <= self.load_tolerance < 1):
            raise BadInput(f"load_tolerance must lie in [0, 1) habitual loads, got {self.load_tolerance!r}")
        v = self.apposition_mm_per_year
        if not (isinstance(v, (int, float)) and math.isfinite(v) and 0 <= v <= MAX_APPOSITION_MM_PER_YEAR):
            raise BadInput(f"apposition_mm_per_year must lie in [0, {MAX_APPOSITION_MM_PER_YEAR:g}] mm/year (the published "
                           f"periosteal velocities are 0.005-0.1), got {v!r}")
        f = self.apposition_fbm
        if not (isinstance(f, (int, float)) and 0.5 <= f <= 0.98):
            raise BadInput(f"apposition_fbm must lie in [0.5, 0.98] (new cortical bone; above 0.98 the healthy steady "
                           f"state is unstable in the paper preset), got {f!r}")
        k = self.apposition_gain
        if not (isinstance(k, (int, float)) and math.isfinite(k) and 0 <= k <= MAX_APPOSITION_GAIN):
            raise BadInput(f"apposition_gain must lie in [0, {MAX_APPOSITION_GAIN:g}] (0: a velocity that ignores the "
                           f"mechanics), got {k!r}")
        if k > 0 and not v > 0:
            raise BadInput("apposition_gain modulates a moving periosteum; give apposition_mm_per_year > 0 too")
        object.__setattr__(self, "load_ramps", tuple(self._check_ramp(r) for r in self.load_ramps))
        object.__setattr__(self, "activity", self._check_activity(self.activity))

    def _check_ramp(self, ramp) -> tuple:
        if isinstance(ramp, dict):
            unknown = set(ramp) - {"start_day", "end_day", "to", "shape"}
            if unknown:
                raise BadInput(f"unknown load ramp key {sorted(unknown)[0]!r}; a ramp has start_day, end_day, to and "
                               "shape")
            ramp = (ramp.get("start_day"), ramp.get("end_day"), ramp.get("to"), ramp.get("shape", "linear"))
        if len(ramp) not in (3, 4):
            raise BadInput(f"a load ramp is [start_day, end_day, to, shape], got {ramp!r}")
        start, end, to, shape = (*ramp, "linear")[:4]
        try:
            start, end, to = float(start), float(end), float(to)
        except (TypeError, ValueError):
            raise BadInput(f"a load ramp needs numbers for start_day, end_day and to, got {ramp!r}") from None
        if shape not in RAMP_SHAPES:
            raise BadInput(f"unknown load ramp shape {shape!r}; use one of {list(RAMP_SHAPES)}")
        if not (math.isfinite(start) and math.isfinite(end) and 0 <= start < end <= self.duration_days):
            raise BadInput(f"the load ramp from day {start:g} to day {end:g} lies outside the scenario (0 to "
                           f"{self.duration_days:g} days); start and end it inside, start before end")
        lo = 0.0 if shape == "linear" else 1e-12
        if not (math.isfinite(to) and lo <= to <= 10):
            raise BadInput(f"a {shape} load ramp must end at a load factor in {'[0' if lo == 0 else '(0'}, 10], "
                           f"got {to!r}")
        return (start, end, to, shape)

    def _check_activity(self, activity) -> tuple:
        if activity in ((), None, {}):
            return ()
        if isinstance(activity, dict):
            unknown = set(activity) - {"start_day", "start_age_years", "rate_per_year"}
            if unknown:
                raise BadInput(f"unknown activity key {sorted(unknown)[0]!r}; give start_day or start_age_years, and "
                               "rate_per_year")
            if ("start_day" in activity) == ("start_age_years" in activity):
                raise BadInput("the activity schedule needs exactly one of start_day and start_age_years")
            if "start_age_years" in activity:
                if self.age_at_start_years is None:
                    raise BadInput("activity.start_age_years needs the scenario's age_at_start_years; give that, or "
                                   "start_day")
                start = (float(activity["start_age_years"]) - self.age_at_start_years) * DAYS_PER_YEAR
            else:
                start = activity["start_day"]
            activity = (start, activity.get("rate_per_year"))
        try:
            start, rate = float(activity[0]), float(activity[1])
        except (TypeError, ValueError, IndexError):
            raise BadInput(f"the activity schedule is [start_day, rate_per_year], got {activity!r}") from None
        if not (math.isfinite(start) and 0 <= start < self.duration_days):
            raise BadInput(f"the activity decline starts on day {start:g}, outside the scenario (0 to "
                           f"{self.duration_days:g} days); start it inside")
        if not (math.isfinite(rate) and 0 <= rate <= MAX_ACTIVITY_RATE_PER_YEAR):
            raise BadInput(f"activity.rate_per_year must lie in [0, {MAX_ACTIVITY_RATE_PER_YEAR:g}] (a fraction per "
                           f"year: 0.01 is 1 %/yr), got {rate!r}")
        return (start, rate)

    # ----------------------------------------------------------------------------------------- the load
    def load_continuous(self, t_day: float) -> float:
        """The load factor at ``t_day`` before it is cut into pieces: the ``load_factor`` step times every ramp's
        factor and the activity factor (1 = habitual loads)."""
        v = float(value_at(self.load_factor, t_day))
        for start, end, to, shape in self.load_ramps:
            if t_day > start:
                x = min((t_day - start) / (end - start), 1.0)
                v *= 1.0 + (to - 1.0) * x if shape == "linear" else to ** x
        if self.activity and t_day > self.activity[0]:
            start, rate = self.activity
            v *= (1.0 - rate) ** ((t_day - start) / DAYS_PER_YEAR)
        return v

    def _expand_load(self) -> tuple:
        if not self.load_ramps and not self.activity:
            return self.load_factor
        dur, step = self.duration_days, self.load_step_days
        steps = [t for t, _ in self.load_factor]
        windows = [(a, b) for a, b, _, _ in self.load_ramps] + ([(self.activity[0], dur)] if self.activity else [])
        samples = set(steps)
        for a, b in windows:
            samples.update(every(step, min(b, dur), start_day=a).tolist())
            samples.add(min(b, dur))
        samples = sorted(t for t in samples if 0 <= t < dur)
        starts, steps = [], set(steps)
        for t in samples:      # a new piece at every step and wherever the load has moved by more than the tolerance
            if not starts or t in steps or abs(self.load_continuous(t) - self.load_continuous(starts[-1])) \
                    > self.load_tolerance:
                starts.append(t)
        ends = starts[1:] + [dur]
        # each piece carries the curve at its midpoint (second order in the piece's length)
        return tuple((a, self.load_continuous(0.5 * (a + b))) for a, b in zip(starts, ends))

    def load_schedule(self) -> tuple:
        """The load as the simulation applies it: piecewise-constant ``(t_start_day, factor)`` pieces (the
        ``load_factor`` schedule itself unless the scenario has ramps or an activity decline)."""
        return self._load_pieces

    def age_years(self, t_day: float) -> float:
        """The age (years of 365 days) at ``t_day``; NaN when the scenario has no ``age_at_start_years``."""
        if self.age_at_start_years is None:
            return float("nan")
        return self.age_at_start_years + t_day / DAYS_PER_YEAR

    def pth_at(self, t_day: float, params: ModelParams) -> float:
        v = value_at(self.PTH_pM, t_day)
        if v == "normal":
            return params.hormones.PTH_normal_pM
        if v == "osteoporosis":
            return params.hormones.PTH_osteoporosis_pM
        return float(v)

    def load_at(self, t_day: float) -> float:
        """The load factor the simulation applies at ``t_day`` (a piece of :meth:`load_schedule`)."""
        return float(value_at(self._load_pieces, t_day))

    def change_times(self) -> list[float]:
        """Times (days, > 0, < duration) where load or hormone changes: mechanics is refreshed there."""
        ts = {t for t, _ in self.PTH_pM} | {t for t, _ in self._load_pieces}
        return sorted(t for t in ts if 0.0 < t < self.duration_days)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["PTH_pM"] = [list(p) for p in self.PTH_pM]
        d["load_factor"] = [list(p) for p in self.load_factor]
        if self.treatments:
            d["treatments"] = [t.to_dict() for t in self.treatments]
        else:          # an untreated scenario is written as before treatments existed
            del d["treatments"]
        # the life-course keys only where they are used, so the dictionaries of earlier scenarios stay as they were
        for key, default in (("load_ramps", ()), ("activity", ()), ("load_step_days", LOAD_STEP_DAYS),
                             ("load_tolerance", LOAD_TOLERANCE), ("age_at_start_years", None),
                             ("apposition_mm_per_year", 0.0), ("apposition_fbm", NEW_BONE_FBM),
                             ("apposition_gain", 0.0)):
            if d[key] == default:
                del d[key]
        if "load_ramps" in d:
            d["load_ramps"] = [dict(zip(("start_day", "end_day", "to", "shape"), r)) for r in self.load_ramps]
        if "activity" in d:
            d["activity"] = {"start_day": self.activity[0], "rate_per_year": self.activity[1]}
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_dict(cls, d: dict) -> Scenario:
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            import difflib
            bad = sorted(unknown)[0]
            near = difflib.get_close_matches(bad, known, n=1)
            hint = f"; did you mean {near[0]!r}?" if near else f"; valid keys: {sorted(known)}"
            raise BadInput(f"unknown scenario key {bad!r}{hint}")
        d = dict(d)
        try:
            for k in ("PTH_pM", "load_factor"):
                if k in d:
                    d[k] = tuple(tuple(p) for p in d[k])
            if "treatments" in d and isinstance(d["treatments"], (list, tuple)):
                d["treatments"] = tuple(Treatment.from_dict(t) for t in d["treatments"])
            if "load_ramps" in d:
                d["load_ramps"] = tuple(r if isinstance(r, dict) else tuple(r) for r in d["load_ramps"])
            if isinstance(d.get("activity"), list):
                d["activity"] = tuple(d["activity"])
            return cls(**d)
        except BadInput:                          # already one sentence naming the problem
            raise
        except (TypeError, ValueError) as exc:   # e.g. duration_days = "abc", or a schedule that is not pairs
            raise BadInput(f"invalid scenario ({exc}); give duration_days as a number of days and PTH_pM / "
                           "load_factor as lists of [t_start_day, value] pairs") from None

    def with_duration(self, duration_days: float) -> Scenario:
        d = self.to_dict()
        d["duration_days"] = duration_days
        return Scenario.from_dict(d)


YEAR = DAYS_PER_YEAR
HALF_YEAR = DAYS_PER_YEAR / 2.0  # 182.5 d (docs/model.md §1)


def baseline(years: float = 40.0) -> Scenario:
    """Healthy steady state for ``years``: normal PTH, habitual loads (docs/model.md §10.1)."""
    return Scenario("baseline", years * YEAR, description="healthy steady state: PTH 2.907 pM, habitual loads")


def osteoporosis(years: float = 40.0) -> Scenario:
    """PTH raised to P_PTH^OP from t = 0 for ``years`` (docs/model.md §10.1)."""
    return Scenario("osteoporosis", years * YEAR, PTH_pM=((0.0, "osteoporosis"),),
                    description="post-menopausal osteoporosis: PTH raised to P_PTH^OP from t = 0")


def disuse(disuse_days: float = HALF_YEAR, reload_days: float = HALF_YEAR, load_factor: float = 0.2) -> Scenario:
    """Loads x ``load_factor`` for ``disuse_days``, then habitual loads for ``reload_days`` (spaceflight)."""
    return Scenario("disuse", disuse_days + reload_days, load_factor=((0.0, load_factor), (disuse_days, 1.0)),
                    output_every_days=disuse_days / 6.0,
                    description=f"mechanical disuse / spaceflight: loads x {load_factor:g} for {disuse_days:g} d, "
                                f"then reloading for {reload_days:g} d")


def denosumab(years_on: int = 10, years_off: float = 0.0, years_before: float = 10.0) -> Scenario:
    """``years_before`` of osteoporosis, then denosumab 60 mg every 6 months for ``years_on``, then ``years_off``
    without it; the osteoporotic PTH continues throughout (docs/treatments.md §6)."""
    stop = f", then {years_off:g} y off" if years_off else ""
    return Scenario("denosumab" if not years_off else "denosumab-stop", (years_before + years_on + years_off) * YEAR,
                    PTH_pM=((0.0, "osteoporosis"),),
                    treatments=(Treatment("denosumab", 60.0, HALF_YEAR, first_dose_day=years_before * YEAR,
                                          doses=2 * years_on),),
                    description=f"{years_before:g} y osteoporosis, then denosumab 60 mg every 6 months for "
                                f"{years_on:g} y{stop}")


def denosumab_stop() -> Scenario:
    """10 years of osteoporosis, denosumab for 3 years, then 5 years off it (docs/treatments.md §6)."""
    return denosumab(years_on=3, years_off=5.0)


def zoledronate(years_on: int = 3, years_off: float = 5.0, years_before: float = 10.0) -> Scenario:
    """``years_before`` of osteoporosis, then zoledronate 5 mg once a year for ``years_on``, then ``years_off``
    without it; the osteoporotic PTH continues (docs/treatments.md §6)."""
    return Scenario("zoledronate", (years_before + years_on + years_off) * YEAR, PTH_pM=((0.0, "osteoporosis"),),
                    treatments=(Treatment("zoledronate", 5.0, YEAR, first_dose_day=years_before * YEAR,
                                          doses=years_on),),
                    description=f"{years_before:g} y osteoporosis, then zoledronate 5 mg a year for {years_on:g} y, "
                                f"then {years_off:g} y off")


#: the life-course scenarios' ages (years): the section's at day 0, the end, menopause, the start of the decline of
#: activity (docs/life-course.md)
LIFE_COURSE_AGES = {"start": 20.0, "end": 90.0, "menopause": 50.0, "activity_decline": 60.0}
#: the default decline of the equivalent habitual load after 60, per year [A] (docs/life-course.md: steps per day
#: fall about 7 %/yr at 70-90, Jefferis et al. 2015, i.e. about 1.8 %/yr on the load if the stimulus scales as
#: cycles^(1/4), Carter's daily stress stimulus, its exponent not checked here; peak gait forces fall less)
ACTIVITY_RATE_PER_YEAR = 0.01


def life_course(menopause: bool = True, rate_per_year: float = ACTIVITY_RATE_PER_YEAR,
                apposition_mm_per_year: float = APPOSITION_MM_PER_YEAR) -> Scenario:
    """A femoral mid-shaft from age 20 to 90: PTH raised to P_PTH^OP at menopause (50) unless ``menopause`` is
    False, habitual activity declining by ``rate_per_year`` from 60, and the periosteum moving outward at
    ``apposition_mm_per_year`` throughout (docs/life-course.md)."""
    a = LIFE_COURSE_AGES
    pth = ((0.0, "normal"), ((a["menopause"] - a["start"]) * YEAR, "osteoporosis")) if menopause else ((0.0, "normal"),)
    who = "women: menopause (PTH to P_PTH^OP) at 50" if menopause else "men: no menopause"
    return Scenario("life-course" if menopause else "life-course-male", (a["end"] - a["start"]) * YEAR, PTH_pM=pth,
                    activity={"start_age_years": a["activity_decline"], "rate_per_year": rate_per_year},
                    age_at_start_years=a["start"], apposition_mm_per_year=apposition_mm_per_year,
                    description=f"life course from age 20 to 90; {who}; activity declining "
                                f"{100 * rate_per_year:g} %/yr from 60; periosteal apposition "
                                f"{1000 * apposition_mm_per_year:g} um/yr")


def life_course_male() -> Scenario:
    """:func:`life_course` without menopause: normal PTH throughout, activity declining from 60, apposition."""
    return life_course(menopause=False)


BUILTIN = {"baseline": baseline, "osteoporosis": osteoporosis, "disuse": disuse, "spaceflight": disuse,
           "denosumab": denosumab, "denosumab-stop": denosumab_stop, "zoledronate": zoledronate,
           "life-course": life_course, "life-course-male": life_course_male}


def builtin(name: str, years: float | None = None) -> Scenario:
    """A built-in scenario by name (baseline, osteoporosis, disuse, spaceflight, denosumab, denosumab-stop,
    zoledronate, life-course, life-course-male); ``years`` sets the duration of those whose factory takes one
    (baseline, osteoporosis), the others keep their own."""
    try:
        factory = BUILTIN[name]
    except KeyError:
        raise BadInput(f"unknown scenario {name!r}; use one of {sorted(BUILTIN)} or a scenario TOML file") from None
    if years is not None and "years" in inspect.signature(factory).parameters:
        return factory(years=years)
    return factory()


def load_scenario(name_or_path: str, years: float | None = None) -> Scenario:
    """A built-in scenario by name (``years`` as for :func:`builtin`), or a scenario from a TOML file (its
    ``[scenario]`` table or top level; its own duration)."""
    from pathlib import Path
    p = Path(name_or_path)
    if name_or_path in BUILTIN:
        return builtin(name_or_path, years)
    if not p.exists():
        raise BadInput(f"unknown scenario {name_or_path!r}: not a built-in ({sorted(BUILTIN)}) and no such file")
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    try:
        data = tomllib.loads(p.read_text())
    except Exception as exc:
        raise BadInput(f"cannot read scenario file {p}: {exc}") from None
    return Scenario.from_dict(data.get("scenario", data))
