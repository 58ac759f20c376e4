"""Fuzzy steering engine (services/planner/fuzzy.py), its data file and `cushion fuzzy`.

Tolerances: identities of the engine (mirror, wrap, clip, exact centroid of the worked example)
are checked to 1e-9 deg, agreement with the scikit-fuzzy oracle to 0.01 deg (the issue's
figure), memberships to 1e-12.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import skfuzzy  # noqa: F401  a dev dependency: imported plainly so the oracle test cannot skip
from hypothesis import given, settings
from hypothesis import strategies as st

from services.planner import fuzzy_cli
from services.planner.fuzzy import (
    INPUTS,
    OUTPUT,
    FuzzyConfigError,
    FuzzyInputError,
    FuzzySystem,
)
from tests.bench.bench_fuzzy import build_skfuzzy, random_inputs

EXAMPLE = (1.1, 2.3, 3.0, 15.0)
EXAMPLE_A_D = 255.0 / 29.0  # 8.7931 deg, the exact centroid of the paper's worked example
ORACLE_TOL = 0.01  # deg
IDENT_TOL = 1e-9  # deg

SYSTEM = FuzzySystem.default()
SAMPLED = SYSTEM.with_method("sampled")


# -- (a) the paper's worked example ------------------------------------------------------------


def test_worked_example_memberships_rules_and_output():
    e = SYSTEM.explain(*EXAMPLE)
    mu = e.memberships
    assert mu["D_L"]["N"] == pytest.approx(0.5, abs=1e-12)
    assert mu["D_F"]["F"] == pytest.approx(0.25, abs=1e-12)
    assert mu["D_R"]["F"] == pytest.approx(4 / 9, abs=1e-12)  # 0.444
    assert mu["A_F"]["Z"] == pytest.approx(5 / 6, abs=1e-12)  # 0.833
    assert mu["A_F"]["RS"] == pytest.approx(1 / 6, abs=1e-12)  # 0.167
    assert mu["D_L"]["F"] == mu["D_F"]["N"] == mu["D_R"]["N"] == 0.0
    assert [f.number for f in e.fired] == [3, 4]
    assert [f.consequent for f in e.fired] == ["TZ", "TRS"]
    assert e.fired[0].strength == pytest.approx(0.25, abs=1e-12)
    assert e.fired[1].strength == pytest.approx(1 / 6, abs=1e-12)  # 0.1667
    assert e.a_d == pytest.approx(EXAMPLE_A_D, abs=IDENT_TOL)
    assert round(e.a_d, 4) == 8.7931
    assert SYSTEM.infer(*EXAMPLE) == pytest.approx(EXAMPLE_A_D, abs=IDENT_TOL)
    # The aggregate is TZ clipped at 0.25 joined with TRS clipped at 1/6.
    assert e.curve.shape == e.universe.shape == SYSTEM.grid.shape
    assert e.curve.max() == pytest.approx(0.25, abs=1e-12)
    assert e.activation == pytest.approx({"TLB": 0.0, "TLS": 0.0, "TZ": 0.25, "TRS": 1 / 6, "TRB": 0.0})


def test_worked_example_on_the_sampled_grid():
    assert SAMPLED.infer(*EXAMPLE) == pytest.approx(EXAMPLE_A_D, abs=0.01)


def test_paper_rules_1_to_5_verbatim():
    want = {"LB": "TZ", "LS": "TZ", "Z": "TZ", "RS": "TRS", "RB": "TRB"}
    for number, (a_f, a_d) in enumerate(want.items(), start=1):
        r = SYSTEM.rules[number - 1]
        assert (r.number, r.conditions, r.consequent) == (number, ("N", "F", "F", a_f), a_d)
    assert [r.number for r in SYSTEM.rules] == list(range(1, 41))


def test_default_loads_the_package_file_via_importlib_resources():
    path = Path(fuzzy_cli.__file__).with_name("fuzzy_rules.toml")
    assert path.read_text(encoding="utf-8") == FuzzySystem.default_text()
    from_path = FuzzySystem.from_file(path)
    x = random_inputs(50, seed=3)
    np.testing.assert_array_equal(from_path.infer_many(x), SYSTEM.infer_many(x))
    assert FuzzySystem.default() is SYSTEM  # loaded once


# -- (b) agreement with scikit-fuzzy ------------------------------------------------------------


# The oracle is the benchmark's: the same Mamdani system built in scikit-fuzzy (every triangle vertex a sample,
# so skfuzzy's interpolated input memberships are exact; fmin AND, clipping, fmax, centroid), here without cache.
def _skfuzzy_sim(system: FuzzySystem):
    return build_skfuzzy(system, cache=False)


def _oracle_inputs() -> np.ndarray:
    # Random points, plus points on the vertices and clip corners where kinks pile up.
    special = [EXAMPLE, (0, 0, 0, -180), (5, 5, 5, 0), (2.2, 1.4, 2.2, 90), (1.8, 1.8, 1.8, -90),
               (0.3, 4.0, 0.3, 45), (4.0, 0.2, 4.0, 0), (1.4, 2.2, 5, -135), (5, 0, 0, 179.9)]
    return np.vstack([random_inputs(400, seed=20261212), np.array(special, dtype=float)])


@pytest.fixture(scope="module")
def oracle():
    x = _oracle_inputs()
    sim = _skfuzzy_sim(SYSTEM)
    # One compute() on arrays runs skfuzzy's own per-element path; checked below against
    # single calls, which take ~50 ms each.
    for i, name in enumerate(INPUTS):
        sim.input[name] = x[:, i]
    sim.compute()
    return x, np.asarray(sim.output[OUTPUT], dtype=float)


def test_skfuzzy_array_mode_equals_single_calls(oracle):
    x, y = oracle
    sim = _skfuzzy_sim(SYSTEM)
    for row, want in zip(x[::45], y[::45], strict=True):
        for name, v in zip(INPUTS, row, strict=True):
            sim.input[name] = v
        sim.compute()
        assert sim.output[OUTPUT] == pytest.approx(want, abs=1e-9)


@pytest.mark.parametrize("method", ["exact", "sampled"])
def test_engine_agrees_with_skfuzzy(oracle, method):
    x, y = oracle
    assert len(x) >= 400
    ours = SYSTEM.with_method(method).infer_many(x)
    diff = np.abs(ours - y)
    assert np.isfinite(y).all()
    assert diff.max() < ORACLE_TOL, f"max |ΔA_D| = {diff.max():.2e} deg at {x[diff.argmax()]}"
    # Single calls are the same computation as the batch.
    singles = np.array([SYSTEM.with_method(method).infer(*row) for row in x[:40]])
    np.testing.assert_allclose(singles, ours[:40], rtol=0, atol=1e-12)


# -- (c) the loader rejects bad files ----------------------------------------------------------


def _bad_file(tmp_path: Path, old: str, new: str) -> Path:
    text = FuzzySystem.default_text()
    assert old in text, old
    path = tmp_path / "rules.toml"
    path.write_text(text.replace(old, new, 1), encoding="utf-8")
    return path


BAD_FILES = {
    "missing rule": ('  [ 38, "N", "N", "N", "Z",  "TLB" ],\n', "",
                     r"no rule covers D_L = N, D_F = N, D_R = N, A_F = Z"),
    "membership gap": ("F = [1.4, 5.0, 8.6]\n\n[inputs.D_R]", "F = [2.5, 5.0, 8.6]\n\n[inputs.D_R]",
                       r"inputs\.D_F: no membership function covers D_F in \[2\.2, 2\.5\] m"),
    "point gap": ("RB = [90.0, 180.0, 270.0]", "RB = [90.0, 170.0, 179.0]",
                  r"inputs\.A_F: no membership function covers A_F = 180 deg"),
    "unknown key": ("step = 0.1", "step = 0.1\nsmoothing = 2", r"defuzzification: unknown key 'smoothing'"),
    "unknown term key": ("[inputs.A_F]\n", "[inputs.A_F]\nperiodic = true\n",
                         r"inputs\.A_F: unknown key 'periodic'"),
    "unknown input": ("[inputs.D_L]", "[inputs.D_X]\nuniverse = [0.0, 1.0]\n[inputs.D_L]",
                      r"inputs: unknown key 'D_X'"),
    "left > peak": ("TZ = [-22.5, 0.0, 22.5]", "TZ = [1.0, 0.0, 22.5]",
                    r"output\.A_D\.terms\.TZ: must be \[left, peak, right\] with left < peak < right"),
    "nan": ("LS = [-180.0, -90.0, 0.0]", "LS = [-180.0, nan, 0.0]",
            r"inputs\.A_F\.terms\.LS\[1\]: must be a finite number, got nan"),
    "inf": ("universe = [-45.0, 45.0]", "universe = [-inf, 45.0]",
            r"output\.A_D\.universe\[0\]: must be a finite number, got -inf"),
    "repeated conditions": ('[ 40, "N", "N", "N", "RB", "TLB" ]', '[ 40, "N", "N", "N", "RS", "TLB" ]',
                            r"row 40: repeats the conditions of rule 39"),
    "unknown rule term": ('[ 40, "N", "N", "N", "RB", "TLB" ]', '[ 40, "N", "N", "N", "RB", "TRX" ]',
                          r"row 40: A_D term 'TRX' is not one of"),
    "misnumbered rule": ('[ 12, "F", "F", "F", "LS", "TLS" ]', '[ 13, "F", "F", "F", "LS", "TLS" ]',
                         r"row 12: is numbered 13"),
    "wrong A_F universe": ("universe = [-180.0, 180.0]", "universe = [-90.0, 90.0]",
                           r"inputs\.A_F\.universe: must be \[-180, 180\]"),
    "bad method": ('method = "exact"', 'method = "mean"', r"defuzzification\.method: must be one of"),
    "not TOML": ("[rules]", "[rules", r"not valid TOML"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_loader_rejects_bad_file(tmp_path, case):
    old, new, match = BAD_FILES[case]
    path = _bad_file(tmp_path, old, new)
    with pytest.raises(FuzzyConfigError, match=match) as info:
        FuzzySystem.from_file(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: ") and "\n" not in msg  # one line naming the file
    assert isinstance(info.value, ValueError)


def test_loader_missing_file(tmp_path):
    with pytest.raises(FuzzyConfigError, match=r"cannot read the fuzzy rules file"):
        FuzzySystem.from_file(tmp_path / "nope.toml")


def test_narrow_output_term_rejected_for_the_grid():
    text = FuzzySystem.default_text().replace("step = 0.1", "step = 30.0")
    # Still covers the universe, but no grid point (-45, -15, 15, 45) falls inside TLS.
    text = text.replace("TLS = [-45.0, -22.5, 0.0]", "TLS = [-44.0, -30.0, -16.0]")
    with pytest.raises(FuzzyConfigError, match=r"TLS: is narrower than the grid step 30"):
        FuzzySystem.from_text(text, "narrow.toml")


# -- (d) properties ------------------------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6)
dist = st.floats(min_value=0.0, max_value=5.0)
# Open interval: A_F = +-180 both wrap to -180 (LB), a documented tie.
angle = st.floats(min_value=-179.999, max_value=179.999)


@settings(max_examples=300, deadline=None)
@given(finite, finite, finite, finite)
def test_output_finite_and_within_universe(d_l, d_f, d_r, a_f):
    a_d = SYSTEM.infer(d_l, d_f, d_r, a_f)
    assert math.isfinite(a_d)
    assert -45.0 <= a_d <= 45.0
    # The shoulders TLB/TRB are cut at +-45, so |A_D| <= 37.5 (TRB alone has its centroid there).
    assert abs(a_d) <= 37.5 + IDENT_TOL


def _mirror(d_l, d_f, d_r, a_f):
    return SYSTEM.infer(d_r, d_f, d_l, -a_f)


@settings(max_examples=300, deadline=None)
@given(dist, st.floats(min_value=2.2, max_value=5.0), dist, angle)
def test_mirror_symmetry_when_front_is_clear(d_l, d_f, d_r, a_f):
    # N(D_F) = 0 for D_F >= 2.2, so none of the tie rules 23, 36-40 can fire.
    assert _mirror(d_l, d_f, d_r, a_f) == pytest.approx(-SYSTEM.infer(d_l, d_f, d_r, a_f), abs=IDENT_TOL)


@settings(max_examples=300, deadline=None)
@given(dist, dist, st.floats(min_value=2.2, max_value=5.0), st.one_of(st.floats(-179.999, -90.0),
                                                                      st.floats(90.0, 179.999)),
       st.booleans())
def test_mirror_symmetry_when_goal_is_not_ahead_and_a_side_is_clear(d_a, d_f, d_b, a_f, swap):
    # Z(A_F) = 0 for |A_F| >= 90 (rule 23 cannot fire) and one side >= 2.2 has N = 0 (rules
    # 36-40 cannot fire).
    d_l, d_r = (d_b, d_a) if swap else (d_a, d_b)
    assert _mirror(d_l, d_f, d_r, a_f) == pytest.approx(-SYSTEM.infer(d_l, d_f, d_r, a_f), abs=IDENT_TOL)


def test_mirror_table_exceptions_are_exactly_the_documented_ties():
    table = {r.conditions: r.consequent for r in SYSTEM.rules}
    flip_a = {"LB": "RB", "LS": "RS", "Z": "Z", "RS": "LS", "RB": "LB"}
    flip_d = {"TLB": "TRB", "TLS": "TRS", "TZ": "TZ", "TRS": "TLS", "TRB": "TLB"}
    asym = sorted(r.number for r in SYSTEM.rules
                  if table[(r.conditions[2], r.conditions[1], r.conditions[0], flip_a[r.conditions[3]])]
                  != flip_d[r.consequent])
    assert asym == [23, 36, 37, 38, 39, 40]


def test_ties_turn_left():
    # Front near, goal dead ahead, sides clear: left (rule 23).
    assert SYSTEM.infer(5.0, 0.5, 5.0, 0.0) < -20.0
    # Everything near: left whatever the goal (rules 36-40).
    for a_f in (-150.0, -45.0, 0.0, 45.0, 150.0):
        assert SYSTEM.infer(0.5, 0.5, 0.5, a_f) < -30.0
    # A goal exactly behind reads -180 = LB, with all clear: turn left.
    assert SYSTEM.infer(5.0, 5.0, 5.0, 180.0) == pytest.approx(SYSTEM.infer(5.0, 5.0, 5.0, -180.0), abs=0)
    assert SYSTEM.infer(5.0, 5.0, 5.0, 180.0) < -20.0


@settings(max_examples=200, deadline=None)
@given(angle.filter(lambda a: abs(a) > 1e-3))
def test_all_clear_turns_toward_the_goal(a_f):
    assert math.copysign(1.0, SYSTEM.infer(5.0, 5.0, 5.0, a_f)) == math.copysign(1.0, a_f)


def test_policy_examples():
    # Left obstacle near, goal on the left: keep straight (rules 1-3), never turn into it.
    assert SYSTEM.infer(0.5, 5.0, 5.0, -60.0) == pytest.approx(0.0, abs=IDENT_TOL)
    # Front and left near: hard right whatever the goal (rules 26-30); mirror for the right.
    for a_f in (-150.0, -30.0, 0.0, 30.0, 150.0):
        assert SYSTEM.infer(0.5, 0.5, 5.0, a_f) > 20.0
        assert SYSTEM.infer(5.0, 0.5, 0.5, a_f) < -20.0
    # Corridor: both sides near, front clear: straight on (rules 16-20).
    assert SYSTEM.infer(0.5, 5.0, 0.5, 60.0) == pytest.approx(0.0, abs=IDENT_TOL)


@settings(max_examples=200, deadline=None)
@given(dist, dist, dist, angle, st.integers(-3, 3))
def test_angle_wraps_and_distances_clip(d_l, d_f, d_r, a_f, turns):
    base = SYSTEM.infer(d_l, d_f, d_r, a_f)
    assert SYSTEM.infer(d_l, d_f, d_r, a_f + 360.0 * turns) == pytest.approx(base, abs=1e-6)
    assert SYSTEM.infer(d_l + 10.0 * (d_l == 5.0), d_f, d_r, a_f) == pytest.approx(base, abs=0)
    assert SYSTEM.infer(-1.0, d_f, d_r, a_f) == pytest.approx(SYSTEM.infer(0.0, d_f, d_r, a_f), abs=0)


@settings(max_examples=200, deadline=None)
@given(dist, dist, dist, angle)
def test_exact_and_sampled_centroids_agree(d_l, d_f, d_r, a_f):
    exact = SYSTEM.infer(d_l, d_f, d_r, a_f)
    assert SAMPLED.infer(d_l, d_f, d_r, a_f) == pytest.approx(exact, abs=ORACLE_TOL)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_is_rejected(bad):
    with pytest.raises(FuzzyInputError, match="must be finite"):
        SYSTEM.infer(1.0, bad, 1.0, 0.0)
    with pytest.raises(FuzzyInputError):
        SYSTEM.infer_many(np.array([[1.0, 1.0, 1.0, bad]]))


def test_infer_many_shape_and_chunks():
    x = random_inputs(9000, seed=5)  # more than one chunk
    y = SYSTEM.infer_many(x)
    assert y.shape == (9000,)
    np.testing.assert_allclose(y[::500], [SYSTEM.infer(*r) for r in x[::500]], rtol=0, atol=1e-12)
    with pytest.raises(FuzzyInputError, match="shape"):
        SYSTEM.infer_many(np.zeros((3, 3)))


# -- the CLI -------------------------------------------------------------------------------------


def test_cli_worked_example(capsys):
    assert fuzzy_cli.run(["--dl", "1.1", "--df", "2.3", "--dr", "3", "--af", "15"]) == 0
    out = capsys.readouterr().out
    assert "A_D = 8.7931 deg (turn right)" in out
    assert "N=0.5000" in out and "Z=0.8333" in out and "RS=0.1667" in out
    fired = [line.split()[0] for line in out.splitlines() if "->" in line]
    assert fired == ["3", "4"]


def test_cli_json(capsys):
    assert fuzzy_cli.run(["--dl", "1.1", "--df", "2.3", "--dr", "3", "--af", "-345", "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["given"]["A_F"] == -345.0 and obj["inputs"]["A_F"] == pytest.approx(15.0, abs=1e-12)
    assert [r["rule"] for r in obj["fired_rules"]] == [3, 4]
    assert obj["fired_rules"][1]["strength"] == pytest.approx(1 / 6, abs=1e-12)
    assert obj["A_D_deg"] == pytest.approx(EXAMPLE_A_D, abs=IDENT_TOL)


@pytest.mark.parametrize("argv", [["--dl", "nan", "--df", "1", "--dr", "1", "--af", "0"],
                                  ["--dl", "1", "--df", "1", "--dr", "1", "--af", "inf"],
                                  ["--dl", "x", "--df", "1", "--dr", "1", "--af", "0"],
                                  ["--dl", "1", "--df", "1", "--dr", "1"]])
def test_cli_bad_numbers_one_line_exit_2(capsys, argv):
    assert fuzzy_cli.run(argv) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err.count("\n") == 1 and cap.err.startswith("error: cushion fuzzy:")


def test_cli_bad_rules_file_one_line_exit_2(capsys, tmp_path):
    path = _bad_file(tmp_path, '  [ 38, "N", "N", "N", "Z",  "TLB" ],\n', "")
    assert fuzzy_cli.run(["--dl", "1", "--df", "1", "--dr", "1", "--af", "0", "--rules", str(path)]) == 2
    cap = capsys.readouterr()
    assert cap.err.count("\n") == 1 and "no rule covers" in cap.err and str(path) in cap.err


def test_cli_other_rules_file(capsys, tmp_path):
    path = _bad_file(tmp_path, 'method = "exact"', 'method = "sampled"')
    assert fuzzy_cli.run(["--dl", "1.1", "--df", "2.3", "--dr", "3", "--af", "15", "--rules", str(path)]) == 0
    assert "centroid: sampled" in capsys.readouterr().out
