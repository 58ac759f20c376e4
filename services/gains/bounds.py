"""What a gain request is bounded by: load mismatch, wheel forces, initial-error box, defaults.

Load mismatch. The controller knows a nominal inertia (load m_nom); the true load m gives
the input-gain mismatch b = M0,nom / M0,true, b = (M + m_nom)/(M + m) on x and y and
(I0 + m_nom r0²)/(I0 + m r0²) on θ, and the feedforward through the nominal model leaves
the disturbance w = (b − 1) r̈ with r̈ the reference acceleration (θ̈_d on θ). For a load
interval [m_lo, m_hi], b lies in [b_min, b_max] (`load_mismatch`) and, for a given b,
|w| ≤ w̄(b) = |b − 1| · r̈_max.

Wheel forces: the controller sends u = B⁻¹(θ) M0,nom Ẍ_cmd with B⁻¹ = Bᵀ diag(2/3, 2/3,
1/(3l²)) (corrected B); the worst case over θ of max_i |u_i| for per-axis acceleration
bounds is `wheel_force_bound`, and `axis_budgets` splits a wheel limit f_max (default the
twin's 750 N, so the certified set never saturates) into per-axis feedback budgets u after
the reference feedforward has taken its share.

Units: m, rad, s, kg, N. Pure: arithmetic on the robot model, no I/O.
"""

from __future__ import annotations

import math

from services.common.model import PlantParams

AXES = ("x", "y", "theta")

#: Defaults of the reference class and the requirements (see GainSynthesizer.solve).
DEFAULT_LOAD_RANGE = (0.0, 75.0)
DEFAULT_M_NOM = 60.0
DEFAULT_MARGIN = 0.95
DEFAULT_DECAY = 0.35
#: x/y decay rate (1/s): with the minimum-effort objective a narrow load interval around the
#: nominal (b ≈ 1, hence w ≈ 0) leaves only the decay rate to set the gains; 0.35 gave a
#: position loop of kp ≈ −0.18 at 60–60 kg, 1.0 settles position errors in ≈ 3 s.
DEFAULT_DECAY_LIN = 1.0
DEFAULT_ALPHA_PLAN = 1.0
DEFAULT_ACC_PLAN = 0.6
DEFAULT_Y_LIN = 0.25
DEFAULT_INIT_ERROR = (0.05, 0.0)
DEFAULT_THETA_SHARE = 0.2
#: Heading step of eq. (13) (π/4 → 0.136 rad), the default step of `analyse`.
EQ13_STEP = math.pi / 4 - 0.136


def finite(name: str, v: float, lo: float | None = None, strict: bool = False) -> float:
    """v as a float if it is a finite number (not a bool) and ≥ lo (> lo if strict); ValueError naming `name`."""
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {v!r}.")
    if lo is not None and (v < lo or (strict and v == lo)):
        raise ValueError(f"{name} must be {'>' if strict else '>='} {lo}, got {v!r}.")
    return float(v)


def nonneg_pair(name: str, v) -> tuple[float, float]:
    """v as two finite floats ≥ 0 (a load range, an initial-error box); ValueError naming `name`."""
    try:
        t = tuple(float(x) for x in v)
    except TypeError as exc:
        raise ValueError(f"{name} must be two numbers, got {v!r}.") from exc
    if len(t) != 2 or not all(math.isfinite(x) and x >= 0 for x in t):
        raise ValueError(f"{name} must be two finite numbers >= 0, got {v!r}.")
    return t  # type: ignore[return-value]


def load_mismatch(plant: PlantParams, m_nom: float, load_range: tuple[float, float]) -> dict[str, tuple[float, float]]:
    """Input-gain mismatch interval (b_min, b_max) per axis, b = M0,nom/M0,true (dimensionless).

    x, y: (M + m_nom)/(M + m); θ: (I0 + m_nom r0²)/(I0 + m r0²); m over load_range (kg).
    b_min is reached at the heaviest load, b_max at the lightest.
    """
    lo, hi = load_range
    lin = (plant.M + m_nom) / (plant.M + hi), (plant.M + m_nom) / (plant.M + lo)
    ang = ((plant.I0 + m_nom * plant.r0**2) / (plant.I0 + hi * plant.r0**2),
           (plant.I0 + m_nom * plant.r0**2) / (plant.I0 + lo * plant.r0**2))
    return {"x": lin, "y": lin, "theta": ang}


def wheel_force_bound(plant: PlantParams, m_nom: float, acc_x: float, acc_y: float, acc_theta: float) -> float:
    """Worst case over θ of max_i |f_i| (N) for |Ẍ_cmd| ≤ (acc_x, acc_y, acc_theta) per axis.

    The controller sends u = B⁻¹(θ) M0,nom Ẍ_cmd with B⁻¹ = Bᵀ diag(2/3, 2/3, 1/(3l²)) (the
    corrected B), i.e. f_i = (2/3)(−sin φ_i F_x + cos φ_i F_y) + F_θ/(3l), F = M0,nom Ẍ_cmd,
    φ_i = θ + 2π(i−1)/3. Over θ the first term reaches (2/3)·|(F_x, F_y)|, so
    |f_i| ≤ (2/3)(M + m_nom)·hypot(acc_x, acc_y) + (I0 + m_nom r0²)·acc_theta/(3l), attained
    for some θ and signs. Accelerations in m/s² (x, y) and rad/s² (θ).
    """
    m_t = plant.M + m_nom
    i_t = plant.I0 + m_nom * plant.r0**2
    return (2.0 / 3.0) * m_t * math.hypot(acc_x, acc_y) + i_t * acc_theta / (3.0 * plant.l)


def axis_budgets(plant: PlantParams, m_nom: float, f_max: float, acc_plan: float, alpha_plan: float,
                 theta_share: float) -> dict[str, float]:
    """Per-axis feedback-acceleration budgets u (m/s², m/s², rad/s²) from a wheel-force limit f_max (N).

    The feedforward M0,nom Ẍ_d of the reference class takes f_ff = wheel_force_bound(acc_plan,
    acc_plan, alpha_plan) of every wheel; θ gets theta_share of the rest and x, y (equal
    budgets) the remainder, so by the triangle inequality on `wheel_force_bound`
    f_ff + (2/3)(M+m_nom)·hypot(u_x, u_y) + I_nom u_θ/(3l) = f_max. ValueError if the
    feedforward alone reaches f_max.
    """
    f_ff = wheel_force_bound(plant, m_nom, acc_plan, acc_plan, alpha_plan)
    budget = f_max - f_ff
    if budget <= 0:
        raise ValueError(f"the reference feedforward alone needs {f_ff:.1f} N per wheel, at or above f_max = "
                         f"{f_max} N; lower acc_plan/alpha_plan or raise f_max.")
    i_t = plant.I0 + m_nom * plant.r0**2
    u_th = theta_share * budget * 3.0 * plant.l / i_t
    u_lin = (1.0 - theta_share) * budget * 3.0 / (2.0 * math.sqrt(2.0) * (plant.M + m_nom))
    return {"x": u_lin, "y": u_lin, "theta": u_th}


def box_vertices(init_error: tuple[float, float]) -> tuple[tuple[float, float], ...]:
    """Vertices of the initial-error box |e1| ≤ ē1, |e2| ≤ ē2 that a symmetric ellipsoid must contain."""
    e1, e2 = abs(float(init_error[0])), abs(float(init_error[1]))
    if e1 == 0.0 and e2 == 0.0:
        return ()
    if e1 == 0.0 or e2 == 0.0:
        return ((e1, e2),)
    return ((e1, e2), (e1, -e2))

