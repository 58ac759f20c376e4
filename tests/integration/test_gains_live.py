"""The gain manager live: LMI gains latched at start, re-solved when the load changes, adopted bumplessly."""


import numpy as np
import pytest

from services.common.gains import Gains
from services.common.limits import A_SAFE
from services.common.reference import RefSample, reference_at
from services.controller import core as ctl
from services.run.cli import run

pytestmark = pytest.mark.integration


def test_load_change_resolves_and_the_controller_adopts_without_a_bump(run_args):
    """eq13-step: the load report comes just after the heading step, while the θ error is large."""
    seen = {}
    args = run_args("--scenario", "eq13-step", "--load-change", "10.05:15", name="live")
    args.duration = 16.0
    code, s = run(args, on_started=lambda stack, watch: seen.setdefault("watch", watch))
    assert code == 0, s["failures"]
    published = s["gains"]["published"]
    assert [g["source"] for g in published] == ["lmi:0-75kg", "lmi:5-25kg"]
    assert all(g["certified_bound"] <= A_SAFE for g in published)
    assert published[0]["kp"] != published[1]["kp"], "a narrower interval gives other gains"
    adopted = [e for e in s["events"]["controller"] if e.startswith("gains from lmi:5-25kg")]
    assert len(adopted) == 1, s["events"]["controller"]
    t_adopt = float(adopted[0].split("t=")[1].split(" s")[0])
    assert 10.05 <= t_adopt < 14.0, "adopted after the report, once the re-solve (~0.1-0.3 s wall) is done"
    # |θ̇| ≤ a throughout, and the twin really carried 15 kg from t = 10.05 s.
    assert s["theta_dot_violations"] == 0 and s["max_abs_theta_dot"] <= A_SAFE
    assert any("true load 15 kg" in e for e in s["events"]["twin"])

    # Bumpless: a hard switch at t_adopt would have stepped the wheel forces by `hard` (from the
    # tracking error then); the blended switch changes them per tick by a small fraction of it. The
    # forces are still settling from the heading step at 10 s (over 1 N a tick when a quick re-solve
    # is adopted at once), so what is judged is the change of the per-tick change: a smooth transient
    # keeps it small, a switch of gains shows in it as the step it adds (a hard switch: `hard`).
    watch = seen["watch"]
    states = [watch.states[t] for t in sorted(watch.states)]
    t = np.array([st.stamp_ns / 1e9 for st in states])
    u = np.array([st.u_applied for st in states])
    k = int(np.searchsorted(t, t_adopt))
    ref = watch.refs[max(r for r in watch.refs if r <= states[k].stamp_ns)]
    Xd, Xd_dot, _ = reference_at(RefSample(ref.stamp_ns, ref.Xd, ref.Xd_dot, ref.Xd_ddot, ref.next_ns),
                                     states[k].stamp_ns)
    e1, e2 = np.array(states[k].X) - Xd, np.array(states[k].Xdot) - Xd_dot
    old, new = (Gains(tuple(g["kp"]), tuple(g["kd"]), g["source"]) for g in published)
    p = ctl.ControllerParams()
    hard = ctl.gain_bump_bound(old, new, e1, e2, p.M0_nom, p.l, 1.0, 1.0)
    assert hard > 0.2, f"the switch came when there was nothing to bump (hard-switch jump {hard:.3f} N)"
    d2u = np.max(np.abs(np.diff(u, n=2, axis=0)), axis=1)  # N per tick per tick; d2u[i] ends at t[i + 2]
    window = d2u[(t[2:] >= t_adopt) & (t[2:] < t_adopt + 0.6)]
    assert window.size and window.max() <= hard / 20, (window.max(), hard)
