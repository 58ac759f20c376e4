"""`cushion gains`: synthesise LMI gains with a checked certificate, or analyse a preset (docs/mathematics.md).

    cushion gains [--load-kg M | --load-range LO,HI] [--nominal-kg N] [--a A] [--a-plan X]
                  [--alpha-plan Y] [--acc-plan Z] [--init-error E] [--decay D] [--decay-lin D]
                  [--f-max F | --no-force-bound]
                  [--step S] [--solver clarabel|scs] [--check paper-safe|paper-unconstrained] [--json]

Without --check: synthesise Kp, Kd for the true loads given (default 0–75 kg; --load-kg M is
the interval [M, M]) with the controller assuming --nominal-kg (default 60), and print the
gains and their certificate (--json: the certificate as one JSON object). With --check:
analyse the preset's gains instead (heading steps and the rate-limited class). Exit codes:
0 done (a --check run exits 0 whether or not the preset is certified: read the report);
1 infeasible (the message names the constraint that binds and what to relax) or a
certificate that failed its numpy check; 2 bad arguments (ConfigError, one line).
"""

from __future__ import annotations

import json
import math
import sys

from services.common.gains import GAIN_PRESETS
from services.common.limits import A_SAFE
from services.common.model import DEFAULT_F_MAX
from services.runtime.config import _Parser
from services.runtime.errors import ConfigError

from .bounds import (
    DEFAULT_ACC_PLAN,
    DEFAULT_ALPHA_PLAN,
    DEFAULT_DECAY,
    DEFAULT_DECAY_LIN,
    DEFAULT_INIT_ERROR,
    DEFAULT_LOAD_RANGE,
    DEFAULT_M_NOM,
    EQ13_STEP,
)
from .certificate import Certificate, GainsError, InfeasibleError
from .synthesizer import Analysis, GainSynthesizer


def _parser() -> _Parser:
    p = _Parser(prog="cushion gains", description="LMI gains (docs/mathematics.md) with a numpy-checked certificate "
                "for |θ̇| ≤ a, or the same analysis for a gain preset.")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--load-kg", type=float, metavar="M", help="one true load M (kg): the interval [M, M]")
    g.add_argument("--load-range", metavar="LO,HI", help="true loads LO..HI (kg) (default 0,75)")
    p.add_argument("--nominal-kg", type=float, default=DEFAULT_M_NOM, metavar="N",
                   help="load the controller's nominal M0 assumes (kg, default 60)")
    p.add_argument("--a", type=float, default=A_SAFE, help="safe |θ̇| a (rad/s, default π/6)")
    p.add_argument("--a-plan", type=float, metavar="X", help="planned |θ̇_d| bound (rad/s, default 0.8 a)")
    p.add_argument("--alpha-plan", type=float, default=DEFAULT_ALPHA_PLAN, metavar="Y",
                   help="planned |θ̈_d| bound (rad/s², default 1)")
    p.add_argument("--acc-plan", type=float, default=DEFAULT_ACC_PLAN, metavar="Z",
                   help="planned |ẍ_d|, |ÿ_d| bound (m/s², default 0.6)")
    p.add_argument("--init-error", type=float, default=DEFAULT_INIT_ERROR[0], metavar="E",
                   help="initial heading error covered (rad, default 0.05); also the x/y error in m")
    p.add_argument("--decay", type=float, default=DEFAULT_DECAY, metavar="D",
                   help="decay rate α imposed on θ (1/s, default 0.35)")
    p.add_argument("--decay-lin", type=float, default=DEFAULT_DECAY_LIN, metavar="D",
                   help="decay rate α imposed on x and y (1/s, default 1)")
    f = p.add_mutually_exclusive_group()
    f.add_argument("--f-max", type=float, default=DEFAULT_F_MAX, metavar="F",
                   help=f"per-wheel force limit the certificate respects (N, default {DEFAULT_F_MAX:g})")
    f.add_argument("--no-force-bound", action="store_true", help="impose no wheel-force bound (still reported)")
    p.add_argument("--step", type=float, default=EQ13_STEP, metavar="S",
                   help="heading step analysed with --check (rad, default eq. 13's 0.649)")
    p.add_argument("--solver", choices=["clarabel", "scs"], default="clarabel", help="SDP solver (default clarabel)")
    p.add_argument("--check", choices=sorted(GAIN_PRESETS), help="analyse this preset instead of synthesising")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def _load_range(args) -> tuple[float, float]:
    if args.load_kg is not None:
        return (args.load_kg, args.load_kg)
    if args.load_range is None:
        return DEFAULT_LOAD_RANGE
    parts = args.load_range.split(",")
    try:
        lo, hi = (float(x) for x in parts)
    except ValueError:
        raise ConfigError(f"cushion gains: --load-range must be LO,HI in kg, got {args.load_range!r}") from None
    return (lo, hi)


def _fmt_synthesis(c: Certificate) -> str:
    r = c.reference
    lines = [f"LMI gains (docs/mathematics.md) for true loads {r.load_range[0]:g}–{r.load_range[1]:g} kg, controller "
             f"nominal {r.m_nom:g} kg",
             f"  {'axis':<6} {'kp (1/s²)':>11} {'kd (1/s)':>10} {'b range':>15} {'decay':>6} {'λ':>7} "
             f"{'|e2| ≤':>14} {'peak |Kξ|':>15}"]
    for name, ac in c.axes.items():
        u = "rad" if name == "theta" else "m"
        lines.append(f"  {name:<6} {ac.kp:>11.4f} {ac.kd:>10.4f} {f'[{ac.b_min:.3f}, {ac.b_max:.3f}]':>15} "
                     f"{ac.alpha:>6.3g} {ac.lam:>7.3f} {f'{ac.y_bound:.4f} {u}/s':>14} {f'{ac.effort:.3f} {u}/s²':>15}")
    th = c.axes["theta"]
    lim = f"limit {c.f_max:g} N" if c.f_max is not None else "no limit imposed"
    lines += [
        f"covers: {r.describe()}",
        f"certified: |θ̇| ≤ a_plan + |e2,θ| = {r.a_plan:.4f} + {th.y_bound:.4f} = {c.theta_rate_bound:.4f} rad/s "
        f"≤ a = {c.a:.4f} rad/s",
        f"           wheel force ≤ {c.wheel_force_bound:.1f} N ({lim}); sampled loop stable at {c.control_hz} Hz",
        f"solver {c.solver}, status {c.status}, {c.solves} SDP solves, {c.solve_time_s * 1e3:.1f} ms; "
        f"certificate re-checked in numpy",
    ]
    return "\n".join(lines)


def _fmt_analysis(an: Analysis) -> str:
    g, r, s, rl = an.gains, an.reference, an.step, an.rate_limited
    ok = lambda flag: "certified" if flag else "NOT certified"  # noqa: E731
    ys = ", ".join(f"{k} {v.y_bound:.4f} {'rad' if k == 'theta' else 'm'}/s" for k, v in rl.axes.items())
    return "\n".join([
        f"Analysis of {an.name}: Kp = diag{tuple(g.kp)}, Kd = diag{tuple(g.kd)}; true loads "
        f"{r.load_range[0]:g}–{r.load_range[1]:g} kg, controller nominal {r.m_nom:g} kg",
        "  decay rate (one quadratic Lyapunov function over the loads): "
        + ", ".join(f"{k} {v:.3f}" for k, v in an.decay.items()) + " 1/s",
        f"  heading steps: |θ̇| ≤ {s.rate_per_rad:.4f} rad/s per rad of step; a {s.step:.4f} rad step: |θ̇| ≤ "
        f"{s.theta_rate_bound:.4f} rad/s, {ok(s.theta_rate_bound <= an.a)} (a = {an.a:.4f}); largest certified "
        f"step {s.max_safe_step:.4f} rad",
        f"  rate-limited class (|θ̇_d| ≤ {r.a_plan:.4f} rad/s, |θ̈_d| ≤ {r.alpha_plan:g} rad/s², |ẍ_d|, |ÿ_d| ≤ "
        f"{r.acc_plan:g} m/s², initial |e| ≤ {r.init_error[0]:g}): |e2| ≤ {ys}",
        f"    |θ̇| ≤ {r.a_plan:.4f} + {rl.axes['theta'].y_bound:.4f} = {rl.theta_rate_bound:.4f} rad/s, "
        f"{ok(rl.certified)}; largest a_plan certified at this |θ̈_d|: {rl.max_a_plan:.4f} rad/s",
        f"solver {an.solver}, {an.solves} SDP solves, {an.solve_time_s * 1e3:.1f} ms; ellipsoids re-checked in numpy",
    ])


def main(argv: list[str]) -> int:
    """Entry point of `cushion gains`; returns the exit code (ConfigError for bad arguments)."""
    args = _parser().parse_args(argv)
    load_range = _load_range(args)
    for name in ("a", "alpha_plan", "acc_plan", "init_error", "decay", "decay_lin", "f_max", "step", "nominal_kg"):
        v = getattr(args, name)
        if not math.isfinite(v):
            raise ConfigError(f"cushion gains: --{name.replace('_', '-')} must be finite, got {v}")
    try:
        synth = GainSynthesizer(m_nom=args.nominal_kg, solver=args.solver)
        if args.check:
            an = synth.analyse(args.check, load_range, a=args.a, step=args.step, a_plan=args.a_plan,
                               alpha_plan=args.alpha_plan, init_error=(args.init_error, 0.0), acc_plan=args.acc_plan,
                               init_error_lin=(args.init_error, 0.0))
            print(json.dumps(an.to_dict(), indent=2) if args.json else _fmt_analysis(an))
            return 0
        cert = synth.solve(load_range, a=args.a, a_plan=args.a_plan, alpha_plan=args.alpha_plan,
                           init_error=(args.init_error, 0.0), decay=args.decay, decay_lin=args.decay_lin,
                           acc_plan=args.acc_plan,
                           init_error_lin=(args.init_error, 0.0), f_max=None if args.no_force_bound else args.f_max)
    except InfeasibleError as exc:
        if args.json:
            print(json.dumps({"status": "infeasible", "axis": exc.axis, "binding": list(exc.binding),
                              "relax": list(exc.relax), "message": str(exc)}))
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except GainsError as exc:
        if args.json:
            print(json.dumps({"status": "failed", "message": str(exc)}))
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:  # a request the synthesizer refuses (one sentence)
        raise ConfigError(f"cushion gains: {exc}") from None
    print(json.dumps(cert.to_dict(), indent=2) if args.json else _fmt_synthesis(cert))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
