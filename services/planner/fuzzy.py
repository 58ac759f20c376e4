"""Mamdani fuzzy steering of the cushion robot (paper Section III; docs/fuzzy.md).

Four inputs, one output, names as in the paper:

- D_L, D_F, D_R [m]: distance from the robot's surface to the nearest obstacle on the left,
  in front and on the right (terms N, F by default); clipped into their universe, [0, 5].
- A_F [deg]: angle from the robot's forward direction to the goal, positive = goal to the
  right (terms LB, LS, Z, RS, RB); wrapped to [-180, 180).
- A_D [deg]: steering angle, positive = turn right (terms TLB, TLS, TZ, TRS, TRB) on [-45, 45].

Inference is the paper's Mamdani scheme: min for AND, min implication (each rule clips its
consequent at its firing strength), max aggregation, and the centroid of eq. (9). The
centroid is either exact on the continuum (method "exact": the aggregate is piecewise linear
and every kink is located, so the integral is exact) or taken over the aggregate sampled on
a grid (method "sampled", as scikit-fuzzy does). Both are vectorised numpy (`infer_many`,
a few tens of microseconds for one row); a single "exact" call (`infer`, the planner's) takes
the closed-form scalar path `_FastPath` when the output terms form a chain (the default's
do), a few microseconds, and agrees with the vectorised engine to ~1e-14 deg.

Universes, membership functions and the rule table live in one data file,
`fuzzy_rules.toml` next to this module; `FuzzySystem.default()` loads it. The loader checks
that the rule base covers every input region (every point of each universe has a term with
membership > 0, and every combination of input terms has exactly one rule), so "no rule
fired" cannot happen at run time; a bad file raises FuzzyConfigError with one sentence that
names the file and the place.

This module is a pure core: numpy and the standard library only, and no I/O apart from the
data-file loader.
"""

from __future__ import annotations

import itertools
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

INPUTS: tuple[str, ...] = ("D_L", "D_F", "D_R", "A_F")
"""Input names in the order of `infer`'s arguments and of the rule-table columns."""
OUTPUT = "A_D"
METHODS = ("exact", "sampled")
UNITS = {"D_L": "m", "D_F": "m", "D_R": "m", "A_F": "deg", "A_D": "deg"}
DEFAULT_FILE = "fuzzy_rules.toml"

_A_F_UNIVERSE = (-180.0, 180.0)
_MAX_GRID = 100_001  # a finer output grid only costs time; nobody needs 1e-4 deg
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


class FuzzyConfigError(ValueError):
    """A bad fuzzy data file (or mapping): one sentence naming the file and the place."""


class FuzzyInputError(ValueError):
    """A non-finite input to the fuzzy system."""


class FuzzyInferenceError(ValueError):
    """No rule fired; the load-time coverage check makes this unreachable for a loaded file."""


@dataclass(frozen=True)
class Triangle:
    """Triangular membership function [left, peak, right] with left < peak < right (units of its variable)."""

    left: float
    peak: float
    right: float

    def __call__(self, x: float | np.ndarray) -> float | np.ndarray:
        x = np.asarray(x, dtype=float)
        mu = np.maximum(np.minimum((x - self.left) / (self.peak - self.left),
                                   (self.right - x) / (self.right - self.peak)), 0.0)
        return float(mu) if mu.ndim == 0 else mu


@dataclass(frozen=True)
class Variable:
    """A linguistic variable: its universe [lo, hi] and its terms in file order."""

    name: str
    universe: tuple[float, float]
    terms: dict[str, Triangle] = field(hash=False)

    @property
    def unit(self) -> str:
        return UNITS[self.name]

    @property
    def term_names(self) -> tuple[str, ...]:
        return tuple(self.terms)


@dataclass(frozen=True)
class Rule:
    """Rule `number` (1-based, as in the paper): if D_L, D_F, D_R, A_F are `conditions`, A_D is this."""

    number: int
    conditions: tuple[str, str, str, str]  # one term per input, in INPUTS order
    consequent: str

    def __str__(self) -> str:
        ifs = ", ".join(f"{n} is {t}" for n, t in zip(INPUTS, self.conditions, strict=True))
        return f"Rule {self.number}: If {ifs}, then {OUTPUT} is {self.consequent}."


@dataclass(frozen=True)
class FiredRule:
    """A rule with firing strength > 0 (the min of its four memberships)."""

    number: int
    conditions: dict[str, str]
    consequent: str
    strength: float


@dataclass(frozen=True, eq=False)
class Explanation:
    """Everything `infer` computed for one input, for display and tests.

    inputs: the values used [m, m, m, deg]: distances clipped into their universes, A_F wrapped.
    memberships: input name -> term -> membership in [0, 1].
    fired: the rules that fired, in rule-number order.
    activation: output term -> clip level (max strength over its rules; 0 if none fired).
    universe, curve: the aggregated output membership sampled on the output grid [deg].
    a_d: the defuzzified steering angle [deg], positive = turn right.
    method: "exact" or "sampled" (how a_d was defuzzified).
    """

    inputs: dict[str, float]
    memberships: dict[str, dict[str, float]]
    fired: tuple[FiredRule, ...]
    activation: dict[str, float]
    universe: np.ndarray
    curve: np.ndarray
    a_d: float
    method: str

    def to_dict(self, *, with_curve: bool = False) -> dict[str, Any]:
        """A JSON-ready dict (the curve only on request: 900 points is a lot for a terminal)."""
        out: dict[str, Any] = {
            "inputs": dict(self.inputs),
            "memberships": {k: dict(v) for k, v in self.memberships.items()},
            "fired_rules": [{"rule": f.number, "if": dict(f.conditions), "then": f.consequent,
                             "strength": f.strength} for f in self.fired],
            "activation": dict(self.activation),
            "A_D_deg": self.a_d,
            "method": self.method,
        }
        if with_curve:
            out["curve"] = {"A_D_deg": self.universe.tolist(), "membership": self.curve.tolist()}
        return out


# -- loading and checking ---------------------------------------------------------------------


class _Checker:
    """Builds the one-sentence errors of the loader, prefixed by the source name."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, where: str, msg: str) -> FuzzyConfigError:
        return FuzzyConfigError(f"{self.source}: {where}: {msg}" if where else f"{self.source}: {msg}")

    def table(self, where: str, value: Any, required: Sequence[str], optional: Sequence[str] = ()) -> dict:
        if not isinstance(value, Mapping):
            raise self.fail(where, f"must be a table, got {_typename(value)}")
        known = list(required) + list(optional)
        for key in value:
            if key not in known:
                raise self.fail(where, f"unknown key {key!r} (expected {_one_of(known)})")
        for key in required:
            if key not in value:
                raise self.fail(where, f"missing key {key!r}")
        return dict(value)

    def number(self, where: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(where, f"must be a number, got {value!r}")
        if not math.isfinite(value):
            raise self.fail(where, f"must be a finite number, got {value!r}")
        return float(value)

    def numbers(self, where: str, value: Any, n: int) -> list[float]:
        if not isinstance(value, list) or len(value) != n:
            raise self.fail(where, f"must be a list of {n} numbers, got {value!r}")
        return [self.number(f"{where}[{i}]", v) for i, v in enumerate(value)]

    def variable(self, where: str, name: str, value: Any) -> Variable:
        tab = self.table(where, value, ("universe", "terms"))
        lo, hi = self.numbers(f"{where}.universe", tab["universe"], 2)
        if not lo < hi:
            raise self.fail(f"{where}.universe", f"must be [low, high] with low < high, got [{lo:g}, {hi:g}]")
        if name == "A_F" and (lo, hi) != _A_F_UNIVERSE:
            raise self.fail(f"{where}.universe",
                            f"must be [-180, 180] (A_F is a wrapped angle), got [{lo:g}, {hi:g}]")
        terms_in = tab["terms"]
        if not isinstance(terms_in, Mapping) or not terms_in:
            raise self.fail(f"{where}.terms", "must be a non-empty table of term = [left, peak, right]")
        terms: dict[str, Triangle] = {}
        for tname, tri in terms_in.items():
            w = f"{where}.terms.{tname}"
            if not _NAME.match(tname):
                raise self.fail(w, "a term name must be a letter followed by letters, digits or _")
            left, peak, right = self.numbers(w, tri, 3)
            if not left < peak < right:
                raise self.fail(w, f"must be [left, peak, right] with left < peak < right, "
                                   f"got [{left:g}, {peak:g}, {right:g}]")
            if not (left < hi and right > lo):
                raise self.fail(w, f"lies outside the universe [{lo:g}, {hi:g}]")
            terms[tname] = Triangle(left, peak, right)
        var = Variable(name, (lo, hi), terms)
        gap = _coverage_gap(var)
        if gap is not None:
            raise self.fail(where, f"no membership function covers {gap} (every point of the universe "
                                   f"needs a term with membership > 0)")
        return var


def _typename(v: Any) -> str:
    return {dict: "a table", list: "a list", str: "a string"}.get(type(v), type(v).__name__)


def _one_of(names: Sequence[str]) -> str:
    return ", ".join(repr(n) for n in names)


def _coverage_gap(var: Variable) -> str | None:
    """Describe the first part of the universe where every term is 0, or None if there is none.

    Each membership is linear between consecutive critical points (universe ends and triangle
    vertices), so it is either 0 or > 0 on the whole open piece: testing the critical points
    and the midpoints between them is exact.
    """
    lo, hi = var.universe
    cps = sorted({lo, hi} | {v for t in var.terms.values() for v in (t.left, t.peak, t.right) if lo < v < hi})
    probes: list[tuple[float, bool]] = []  # (x, is_critical_point)
    for a, b in itertools.pairwise(cps):
        probes += [(a, True), (0.5 * (a + b), False)]
    probes.append((cps[-1], True))
    xs = np.array([p[0] for p in probes])
    covered = np.zeros(len(xs), dtype=bool)
    for t in var.terms.values():
        covered |= np.asarray(t(xs)) > 0.0
    if covered.all():
        return None
    i = int(np.argmin(covered))
    j = i
    while j + 1 < len(probes) and not covered[j + 1]:
        j += 1
    unit = f" {var.unit}"
    # An uncovered midpoint stands for the open piece around it.
    start, start_closed = (probes[i][0], True) if probes[i][1] else (probes[i - 1][0], False)
    end, end_closed = (probes[j][0], True) if probes[j][1] else (probes[j + 1][0], False)
    if start_closed and end_closed and start == end:
        return f"{var.name} = {start:g}{unit}"
    return f"{var.name} in {'[' if start_closed else '('}{start:g}, {end:g}{']' if end_closed else ')'}{unit}"


@dataclass(frozen=True)
class _Spec:
    inputs: tuple[Variable, ...]
    output: Variable
    rules: tuple[Rule, ...]
    method: str
    step: float
    source: str


def _parse(data: Any, source: str) -> _Spec:
    ck = _Checker(source)
    top = ck.table("", data, ("inputs", "output", "rules"), ("defuzzification", "description"))
    if "description" in top and not isinstance(top["description"], str):
        raise ck.fail("description", "must be a string")

    dfz = ck.table("defuzzification", top.get("defuzzification", {}), (), ("method", "step"))
    method = dfz.get("method", "exact")
    if method not in METHODS:
        raise ck.fail("defuzzification.method", f"must be one of {_one_of(METHODS)}, got {method!r}")
    step = ck.number("defuzzification.step", dfz.get("step", 0.1))
    if not step > 0:
        raise ck.fail("defuzzification.step", f"must be > 0, got {step:g}")

    ins = ck.table("inputs", top["inputs"], INPUTS)
    inputs = tuple(ck.variable(f"inputs.{n}", n, ins[n]) for n in INPUTS)
    outs = ck.table("output", top["output"], (OUTPUT,))
    output = ck.variable(f"output.{OUTPUT}", OUTPUT, outs[OUTPUT])
    lo, hi = output.universe
    if (hi - lo) / step + 1 > _MAX_GRID:
        raise ck.fail("defuzzification.step", f"{step:g} makes more than {_MAX_GRID} grid points on "
                                              f"[{lo:g}, {hi:g}]")

    rules_tab = ck.table("rules", top["rules"], ("table",))
    rows = rules_tab["table"]
    if not isinstance(rows, list) or not rows:
        raise ck.fail("rules.table", "must be a non-empty list of [number, D_L, D_F, D_R, A_F, A_D] rows")
    rules: list[Rule] = []
    seen: dict[tuple[str, ...], int] = {}
    for k, row in enumerate(rows, start=1):
        w = f"rules.table row {k}"
        if not isinstance(row, list) or len(row) != 2 + len(INPUTS):
            raise ck.fail(w, f"must be [number, D_L, D_F, D_R, A_F, A_D], got {row!r}")
        number, *conds, cons = row
        if isinstance(number, bool) or not isinstance(number, int):
            raise ck.fail(w, f"rule number must be an integer, got {number!r}")
        for var, term in zip(inputs, conds, strict=True):
            if term not in var.terms:
                raise ck.fail(w, f"{var.name} term {term!r} is not one of {_one_of(var.term_names)}")
        if cons not in output.terms:
            raise ck.fail(w, f"{OUTPUT} term {cons!r} is not one of {_one_of(output.term_names)}")
        key = tuple(conds)
        if key in seen:
            raise ck.fail(w, f"repeats the conditions of rule {seen[key]} ({_combo(key)})")
        seen[key] = number
        rules.append(Rule(number, (conds[0], conds[1], conds[2], conds[3]), cons))

    missing = [c for c in itertools.product(*(v.term_names for v in inputs)) if c not in seen]
    if missing:
        more = f" and {len(missing) - 1} more combinations" if len(missing) > 1 else ""
        raise ck.fail("rules.table", f"no rule covers {_combo(missing[0])}{more} (the rule base must "
                                     f"cover every combination of input terms)")
    # Checked after coverage, so a deleted row is reported as the combination it leaves uncovered.
    for k, rule in enumerate(rules, start=1):
        if rule.number != k:
            raise ck.fail(f"rules.table row {k}", f"is numbered {rule.number}; number the rules 1, 2, 3, ... "
                                                  f"in row order")
    return _Spec(inputs, output, tuple(rules), method, step, source)


def _combo(terms: Sequence[str]) -> str:
    return ", ".join(f"{n} = {t}" for n, t in zip(INPUTS, terms, strict=True))


# -- the engine ---------------------------------------------------------------------------------


class FuzzySystem:
    """The fuzzy steering system loaded from a data file; immutable, cheap to call.

    Build it with `FuzzySystem.default()`, `FuzzySystem.from_file(path)` or
    `FuzzySystem.from_mapping(data)`; never directly.
    """

    def __init__(self, spec: _Spec):
        self._spec = spec
        ins, out = spec.inputs, spec.output

        # Input terms flattened into one vector, so all memberships are two ufunc calls.
        tris = [(i, t) for i, v in enumerate(ins) for t in v.terms.values()]
        self._term_var = np.array([i for i, _ in tris])
        left = np.array([t.left for _, t in tris])
        peak = np.array([t.peak for _, t in tris])
        right = np.array([t.right for _, t in tris])
        self._in_left, self._in_right = left, right
        self._in_rise = 1.0 / (peak - left)
        self._in_fall = 1.0 / (right - peak)
        offsets = np.cumsum([0] + [len(v.terms) for v in ins])[:-1]
        self._term_slices = [slice(int(o), int(o) + len(v.terms)) for o, v in zip(offsets, ins, strict=True)]
        self._lo = np.array([v.universe[0] for v in ins])
        self._hi = np.array([v.universe[1] for v in ins])

        # Rules are kept sorted by consequent, so the max aggregation per output term is one
        # np.maximum.reduceat over contiguous groups (much cheaper than a masked max).
        out_names = out.term_names
        rule_idx = np.array([[offsets[i] + ins[i].term_names.index(t) for i, t in enumerate(r.conditions)]
                             for r in spec.rules])
        rule_out = np.array([out_names.index(r.consequent) for r in spec.rules])
        order = np.argsort(rule_out, kind="stable")
        self._rule_idx = rule_idx[order]                      # (R, 4), consequent order
        self._rule_unsort = np.argsort(order)                 # consequent order -> file order
        self._used = np.unique(rule_out)                      # output terms some rule names
        self._group_starts = np.searchsorted(rule_out[order], self._used)
        self._all_used = len(self._used) == len(out_names)

        # Output terms as lines y = s x + c: rising edges first, then falling edges.
        ol = np.array([t.left for t in out.terms.values()])
        op = np.array([t.peak for t in out.terms.values()])
        orr = np.array([t.right for t in out.terms.values()])
        s_rise, s_fall = 1.0 / (op - ol), -1.0 / (orr - op)
        self._n_out = len(out_names)
        s_all = np.concatenate([s_rise, s_fall])
        c_all = np.concatenate([-ol * s_rise, -orr * s_fall])
        self._edge_s, self._edge_c = s_all[:, None], c_all[:, None]              # (2K, 1)
        self._out_lo, self._out_hi = out.universe

        # Kinks of the aggregate that do not depend on the clip levels: universe ends, vertices,
        # and the crossings of any two edges. The level-dependent ones are added per call.
        fixed = [self._out_lo, self._out_hi, *ol, *op, *orr]
        for a, b in itertools.combinations(range(len(s_all)), 2):
            if s_all[a] != s_all[b]:
                fixed.append((c_all[b] - c_all[a]) / (s_all[a] - s_all[b]))
        fixed_arr = np.unique(np.clip(np.array(fixed), self._out_lo, self._out_hi))
        self._fixed = fixed_arr

        # Output grid, the term curves on it, and the weights of the exact integral of the
        # piecewise-linear interpolant (area = w_a . y, moment = w_m . y).
        n_grid = int(math.ceil((self._out_hi - self._out_lo) / spec.step - 1e-9)) + 1
        x = np.linspace(self._out_lo, self._out_hi, n_grid)
        self._grid = x
        self._grid.flags.writeable = False
        self._grid_curves = np.stack([np.asarray(t(x)) for t in out.terms.values()])  # (K, G)
        for name, curve in zip(out_names, self._grid_curves, strict=True):
            # A term invisible on the grid would make a fired rule count for nothing ("sampled").
            if not (curve > 0).any():
                raise FuzzyConfigError(f"{spec.source}: output.{OUTPUT}.terms.{name}: is narrower than the "
                                       f"grid step {spec.step:g} deg (no grid point inside it)")
        dx = np.diff(x)
        w_a = np.zeros(n_grid)
        w_a[:-1] += dx / 2
        w_a[1:] += dx / 2
        w_m = np.zeros(n_grid)
        w_m[:-1] += dx * (2 * x[:-1] + x[1:]) / 6
        w_m[1:] += dx * (x[:-1] + 2 * x[1:]) / 6
        self._w = np.stack([w_a, w_m], axis=1)  # (G, 2)
        self._fast = _FastPath.build(spec) if spec.method == "exact" else None

    # -- construction --

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "<fuzzy rules>") -> FuzzySystem:
        """Build from a parsed TOML mapping; FuzzyConfigError (prefixed by `source`) if it is bad."""
        return cls(_parse(data, source))

    @classmethod
    def from_file(cls, path: str | Path) -> FuzzySystem:
        """Load a TOML data file; FuzzyConfigError (one sentence naming the file) if it is bad."""
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise FuzzyConfigError(f"{p}: cannot read the fuzzy rules file ({exc.strerror or exc})") from None
        return cls.from_text(text, str(p))

    @classmethod
    def from_text(cls, text: str, source: str = "<fuzzy rules>") -> FuzzySystem:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise FuzzyConfigError(f"{source}: not valid TOML ({exc})") from None
        return cls.from_mapping(data, source)

    @staticmethod
    def default_text() -> str:
        """The text of the packaged default data file."""
        return resources.files(__package__).joinpath(DEFAULT_FILE).read_text(encoding="utf-8")

    @classmethod
    def default(cls) -> FuzzySystem:
        """The packaged default system (docs/fuzzy.md); loaded once and shared (it is immutable)."""
        return _default_system()

    def with_method(self, method: str, step: float | None = None) -> FuzzySystem:
        """The same system with another defuzzification method (and optionally grid step, deg)."""
        if method not in METHODS:
            raise ValueError(f"method must be one of {_one_of(METHODS)}, got {method!r}")
        s = self._spec
        step = s.step if step is None else step
        lo, hi = s.output.universe
        if not (math.isfinite(step) and step > 0 and (hi - lo) / step + 1 <= _MAX_GRID):
            raise ValueError(f"step must be a finite number > 0 giving at most {_MAX_GRID} grid points, "
                             f"got {step!r}")
        return FuzzySystem(_Spec(s.inputs, s.output, s.rules, method, step, s.source))

    # -- description --

    @property
    def inputs(self) -> tuple[Variable, ...]:
        return self._spec.inputs

    @property
    def output(self) -> Variable:
        return self._spec.output

    @property
    def rules(self) -> tuple[Rule, ...]:
        return self._spec.rules

    @property
    def method(self) -> str:
        return self._spec.method

    @property
    def step(self) -> float:
        """Output grid step [deg]."""
        return self._spec.step

    @property
    def source(self) -> str:
        return self._spec.source

    @property
    def grid(self) -> np.ndarray:
        """The output grid [deg] (read-only)."""
        return self._grid

    def __repr__(self) -> str:
        return f"FuzzySystem({self.source!r}, {len(self.rules)} rules, method={self.method!r})"

    # -- inference --

    def infer(self, d_l: float, d_f: float, d_r: float, a_f_deg: float) -> float:
        """Steering angle A_D [deg, positive = turn right] for distances [m] and goal angle A_F [deg].

        With method "exact" and output terms that form a chain (the default file's do) this is
        the closed-form scalar engine `_FastPath` (a few µs); otherwise, and always for
        `infer_many`, the vectorised engine (`infer_reference`). The two agree to ~1e-13 deg.
        """
        if self._fast is not None:
            return self._fast.infer(d_l, d_f, d_r, a_f_deg)
        return self.infer_reference(d_l, d_f, d_r, a_f_deg)

    def infer_reference(self, d_l: float, d_f: float, d_r: float, a_f_deg: float) -> float:
        """`infer` through the vectorised engine (the kink-locating centroid), whatever the terms.

        The reference the closed-form path is tested and benchmarked against.
        """
        return float(self.infer_many(np.array([[d_l, d_f, d_r, a_f_deg]], dtype=float))[0])

    def infer_many(self, x: np.ndarray) -> np.ndarray:
        """A_D [deg] for each row [D_L m, D_F m, D_R m, A_F deg] of an (n, 4) array; shape (n,)."""
        x = self._prepare(x)
        if x.shape[0] == 0:
            return np.empty(0)
        # Chunks bound the (n, K, P) temporaries (P ~ 60 kinks, or the whole grid if "sampled").
        chunk = 4096 if self.method == "exact" else max(1, 2_000_000 // (self._n_out * self._grid.size))
        if x.shape[0] <= chunk:
            return self._centroid(self._activation(self._strengths(self._memberships(x))), x)
        return np.concatenate([self._centroid(self._activation(self._strengths(self._memberships(c))), c)
                               for c in np.array_split(x, -(-x.shape[0] // chunk))])

    def explain(self, d_l: float, d_f: float, d_r: float, a_f_deg: float) -> Explanation:
        """Memberships, fired rules, aggregated output curve and A_D for one input (see Explanation)."""
        x = self._prepare(np.array([[d_l, d_f, d_r, a_f_deg]], dtype=float))
        mu = self._memberships(x)
        strengths = self._strengths(mu)
        act = self._activation(strengths)
        a_d = float(self._centroid(act, x)[0])
        curve = np.maximum(np.minimum(self._grid_curves, act[0][:, None]).max(axis=0), 0.0)
        memberships = {v.name: {t: float(m) for t, m in zip(v.term_names, mu[0, sl], strict=True)}
                       for v, sl in zip(self.inputs, self._term_slices, strict=True)}
        in_file_order = strengths[0, self._rule_unsort]
        fired = tuple(
            FiredRule(r.number, dict(zip(INPUTS, r.conditions, strict=True)), r.consequent, float(s))
            for r, s in zip(self.rules, in_file_order, strict=True) if s > 0)
        curve.flags.writeable = False
        return Explanation(
            inputs={n: float(v) for n, v in zip(INPUTS, x[0], strict=True)},
            memberships=memberships,
            fired=fired,
            activation={t: float(a) for t, a in zip(self.output.term_names, act[0], strict=True)},
            universe=self._grid,
            curve=curve,
            a_d=a_d,
            method=self.method,
        )

    # -- the steps --

    def _prepare(self, x: np.ndarray) -> np.ndarray:
        """Validate an (n, 4) input, wrap A_F into [-180, 180) and clip everything into its universe."""
        x = np.array(x, dtype=float, copy=True)
        if x.ndim != 2 or x.shape[1] != len(INPUTS):
            raise FuzzyInputError(f"inputs must have shape (n, 4) [D_L, D_F, D_R, A_F], got {x.shape}")
        if not np.isfinite(x).all():
            bad = x[~np.isfinite(x).all(axis=1)][0]
            raise FuzzyInputError("fuzzy inputs must be finite, got "
                                  + ", ".join(f"{n} = {v}" for n, v in zip(INPUTS, bad, strict=True)))
        a = x[:, 3]
        # Values already in range pass untouched, so A_F = 15 stays exactly 15.
        x[:, 3] = np.where((a >= -180.0) & (a < 180.0), a, np.mod(a + 180.0, 360.0) - 180.0)
        np.clip(x, self._lo, self._hi, out=x)
        return x

    def _memberships(self, x: np.ndarray) -> np.ndarray:
        """(n, T) memberships of every input term (terms of D_L, then D_F, D_R, A_F)."""
        xt = x[:, self._term_var]
        return np.maximum(np.minimum((xt - self._in_left) * self._in_rise,
                                     (self._in_right - xt) * self._in_fall), 0.0)

    def _strengths(self, mu: np.ndarray) -> np.ndarray:
        """(n, R) firing strength of every rule, min over its four memberships (consequent order)."""
        return np.take(mu, self._rule_idx, axis=1).min(axis=2)

    def _activation(self, strengths: np.ndarray) -> np.ndarray:
        """(n, K) clip level of every output term: max strength over the rules that name it."""
        red = np.maximum.reduceat(strengths, self._group_starts, axis=1)
        if self._all_used:
            return red
        act = np.zeros((strengths.shape[0], self._n_out))
        act[:, self._used] = red
        return act

    def _centroid(self, act: np.ndarray, x: np.ndarray) -> np.ndarray:
        """(n,) centroid [deg] of the aggregate max_k min(h_k, term_k) (eq. 9)."""
        k = self._n_out
        if self.method == "exact":
            pts = self._kinks(act)
            lines = pts[:, None, :] * self._edge_s + self._edge_c           # (n, 2K, P)
            agg = np.minimum(lines[:, :k], lines[:, k:])                   # triangles, < 0 outside
            # min(max(mu, 0), h) = max(min(mu, h), 0) for h >= 0: clamp once after the max.
            np.minimum(agg, act[:, :, None], out=agg)
            agg = agg.max(axis=1)
            np.maximum(agg, 0.0, out=agg)
            # Exact integrals of the piecewise-linear aggregate between consecutive kinks.
            dx = np.diff(pts, axis=1)
            y0, y1 = agg[:, :-1], agg[:, 1:]
            area = np.einsum("ij,ij->i", dx, y0 + y1) * 0.5
            moment = np.einsum("ij,ij->i", dx, pts[:, :-1] * (2 * y0 + y1) + pts[:, 1:] * (y0 + 2 * y1)) / 6.0
        else:
            agg = np.minimum(self._grid_curves, act[:, :, None]).max(axis=1)  # (n, G), >= 0 already
            area, moment = (agg @ self._w).T
        if not (area > 0).all():
            bad = x[~(area > 0)][0]
            raise FuzzyInferenceError("no fuzzy rule fired for " + _combo([f"{v:g}" for v in bad]))
        return moment / area

    def _kinks(self, act: np.ndarray) -> np.ndarray:
        """(n, P) sorted abscissae [deg] containing every kink of the aggregate.

        The aggregate is max_k min(h_k, max(0, min(rise_k, fall_k))): its kinks are where two of
        these lines meet. Edge-edge and edge-zero crossings are fixed (precomputed); the rest
        are where an edge reaches a clip level h_j, of its own term or of another one.
        """
        n = act.shape[0]
        levels = (act[:, None, :] - self._edge_c) / self._edge_s               # (n, 2K, K)
        fixed = np.broadcast_to(self._fixed, (n, self._fixed.size))
        pts = np.concatenate([fixed, levels.reshape(n, -1)], axis=1)
        np.clip(pts, self._out_lo, self._out_hi, out=pts)
        pts.sort(axis=1)
        return pts


class _FastPath:
    """Scalar inference for one input with a closed-form exact centroid (method "exact").

    It applies when the output terms form a chain: sorted by peak, p_0 < p_1 < ..., each term
    starts at or after the previous peak (l_k >= p_(k-1)) and ends at or before the next one
    (r_k <= p_(k+1)); the default file's terms do (r_k = l_(k+2) = p_(k+1)). Then on
    [p_k, p_(k+1)] only two clipped edges are non-zero: g = max(0, min(h_k, fall_k)), which never
    increases, and f = max(0, min(h_(k+1), rise_(k+1))), which never decreases, so the aggregate
    max(g, f) crosses over at most once. Its kinks there are the interval ends, where each edge
    reaches its clip level or 0, and that crossing (found exactly: between consecutive kinks of
    g and f, g - f is linear); between kinks the aggregate is linear, so area and first moment
    are exact trapezoid sums. Left of p_0 only the rise of the first term counts, right of the
    last peak only the fall of the last; everything is cut to the output universe.

    Memberships, rule strengths (min) and clip levels (max) are the vectorised engine's
    formulas on Python floats (the same IEEE operations, so the same bits); only the centroid's
    summation order differs (agreement ~1e-13 deg; tests/unit/test_fuzzy_fast.py holds it to 1e-9).
    Only rules whose four input terms all have membership > 0 are visited (at most 16 of them).
    """

    __slots__ = ("_inputs", "_table", "_dims", "_n_out", "_segments", "_source")

    def __init__(self, inputs, table, dims, n_out, segments, source):
        self._inputs, self._table, self._dims = inputs, table, dims
        self._n_out, self._segments, self._source = n_out, segments, source

    @classmethod
    def build(cls, spec: _Spec) -> _FastPath | None:
        """The fast path for `spec`, or None if its output terms do not form a chain."""
        tris = list(spec.output.terms.values())
        order = sorted(range(len(tris)), key=lambda k: tris[k].peak)
        chain = [tris[k] for k in order]
        for prev, cur in itertools.pairwise(chain):
            if not (prev.peak < cur.peak and cur.left >= prev.peak and prev.right <= cur.peak):
                return None
        pos = {k: j for j, k in enumerate(order)}  # file index of an output term -> chain position
        lo, hi = spec.output.universe
        # Segments (a, b, g, f): on [a, b] the fall of chain term g and the rise of chain term f
        # (-1: none) make the aggregate. Each edge is stored as the engine evaluates it.
        bounds = [(-math.inf, chain[0].peak, -1, 0)]
        bounds += [(chain[j].peak, chain[j + 1].peak, j, j + 1) for j in range(len(chain) - 1)]
        bounds.append((chain[-1].peak, math.inf, len(chain) - 1, -1))
        segments = []
        for a, b, g, f in bounds:
            a, b = max(a, lo), min(b, hi)
            if b > a:
                fall = None if g < 0 else (chain[g].right, 1.0 / (chain[g].right - chain[g].peak),
                                           chain[g].right - chain[g].peak)
                rise = None if f < 0 else (chain[f].left, 1.0 / (chain[f].peak - chain[f].left),
                                           chain[f].peak - chain[f].left)
                segments.append((a, b, g, f, fall, rise))
        inputs = []
        for var in spec.inputs:
            inputs.append((var.universe[0], var.universe[1],
                           tuple((j, t.left, t.right, 1.0 / (t.peak - t.left), 1.0 / (t.right - t.peak))
                                 for j, t in enumerate(var.terms.values()))))
        dims = tuple(len(v.terms) for v in spec.inputs)
        table = [0] * math.prod(dims)
        names = [v.term_names for v in spec.inputs]
        out_names = spec.output.term_names
        for r in spec.rules:
            a, b, c, d = (names[i].index(t) for i, t in enumerate(r.conditions))
            table[((a * dims[1] + b) * dims[2] + c) * dims[3] + d] = pos[out_names.index(r.consequent)]
        return cls(tuple(inputs), table, dims, len(chain), tuple(segments), spec.source)

    def infer(self, d_l: float, d_f: float, d_r: float, a_f_deg: float) -> float:
        x = [float(d_l), float(d_f), float(d_r), float(a_f_deg)]
        isfinite = math.isfinite
        if not (isfinite(x[0]) and isfinite(x[1]) and isfinite(x[2]) and isfinite(x[3])):
            raise FuzzyInputError("fuzzy inputs must be finite, got "
                                  + ", ".join(f"{n} = {v}" for n, v in zip(INPUTS, x, strict=True)))
        a = x[3]
        if not -180.0 <= a < 180.0:  # as `FuzzySystem._prepare`: values in range pass untouched
            x[3] = (a + 180.0) % 360.0 - 180.0
        # Memberships > 0 of every input (the engine's clip and triangle formula, on floats).
        mus = []
        for v, (lo, hi, terms) in zip(x, self._inputs, strict=True):
            v = lo if v < lo else hi if v > hi else v
            nz = []
            for j, left, right, rise, fall in terms:
                m1, m2 = (v - left) * rise, (right - v) * fall
                m = m1 if m1 < m2 else m2
                if m > 0.0:
                    nz.append((j, m))
            mus.append(nz)
        # Clip level of every output term (chain order): max over the fired rules of min(mu).
        act = [0.0] * self._n_out
        table = self._table
        _, n1, n2, n3 = self._dims
        m0, m1_, m2_, m3 = mus
        for i0, u0 in m0:
            for i1, u1 in m1_:
                u01 = u0 if u0 < u1 else u1
                for i2, u2 in m2_:
                    u012 = u01 if u01 < u2 else u2
                    base = ((i0 * n1 + i1) * n2 + i2) * n3
                    for i3, u3 in m3:
                        s = u012 if u012 < u3 else u3
                        k = table[base + i3]
                        if s > act[k]:
                            act[k] = s
        area, moment = self._integrals(act)
        if not area > 0.0:
            raise FuzzyInferenceError("no fuzzy rule fired for " + _combo([f"{v:g}" for v in x]))
        return moment / area

    def _integrals(self, act: list[float]) -> tuple[float, float]:
        """Area and first moment [deg] of the aggregate max_k min(h_k, term_k) on the universe."""
        area = moment = 0.0
        for a, b, g, f, fall, rise in self._segments:
            hg = act[g] if g >= 0 else 0.0
            hf = act[f] if f >= 0 else 0.0
            if hg <= 0.0 and hf <= 0.0:
                continue
            pts = [a, b]
            if hg > 0.0:
                r, _, w = fall
                for p in (r - hg * w, r):  # where the fall reaches its clip level, and 0
                    if a < p < b:
                        pts.append(p)
            if hf > 0.0:
                left, _, w = rise
                for p in (left, left + hf * w):  # where the rise leaves 0, and reaches its level
                    if a < p < b:
                        pts.append(p)
            pts.sort()
            gy, fy = [], []
            for p in pts:
                if hg > 0.0:
                    r, s, _ = fall
                    y = (r - p) * s
                    gy.append(0.0 if y < 0.0 else hg if y > hg else y)
                else:
                    gy.append(0.0)
                if hf > 0.0:
                    left, s, _ = rise
                    y = (p - left) * s
                    fy.append(0.0 if y < 0.0 else hf if y > hf else y)
                else:
                    fy.append(0.0)
            x0, g0, f0 = pts[0], gy[0], fy[0]
            y0 = g0 if g0 > f0 else f0
            for x1, g1, f1 in zip(pts[1:], gy[1:], fy[1:], strict=True):
                y1 = g1 if g1 > f1 else f1
                d0, d1 = g0 - f0, g1 - f1
                if d0 > 0.0 > d1:  # g and f cross inside (x0, x1), where both are linear
                    xc = x0 + (x1 - x0) * (d0 / (d0 - d1))
                    yc = g0 + (g1 - g0) * ((xc - x0) / (x1 - x0))
                    dx = xc - x0
                    area += dx * (y0 + yc) * 0.5
                    moment += dx * (x0 * (2.0 * y0 + yc) + xc * (y0 + 2.0 * yc)) / 6.0
                    x0, y0 = xc, yc
                dx = x1 - x0
                area += dx * (y0 + y1) * 0.5
                moment += dx * (x0 * (2.0 * y0 + y1) + x1 * (y0 + 2.0 * y1)) / 6.0
                x0, g0, f0, y0 = x1, g1, f1, y1
        return area, moment


@lru_cache(maxsize=1)
def _default_system() -> FuzzySystem:
    return FuzzySystem.from_text(FuzzySystem.default_text(), f"{DEFAULT_FILE} (package default)")


__all__ = [
    "DEFAULT_FILE", "INPUTS", "METHODS", "OUTPUT", "UNITS",
    "Explanation", "FiredRule", "FuzzyConfigError", "FuzzyInferenceError", "FuzzyInputError",
    "FuzzySystem", "Rule", "Triangle", "Variable",
]
