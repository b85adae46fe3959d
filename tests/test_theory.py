"""Tests for diffscale.theory: critical gains (paper eqs. 7, 19-20, 22, 39), root locus.

Every closed form is checked against something computed another way: an independent
solve of eqs. 19-20 (dense grid + brentq over the whole of (0, pi)), and bisection on K
of max|np.roots(characteristic polynomial)| crossing 1 (first unstable gain of a scan).
"""
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.optimize import brentq

SRC = Path(__file__).resolve().parents[1] / "src"
try:
    import diffscale.theory as th
except ImportError:  # not installed: use the checkout
    sys.path.insert(0, str(SRC))
    import diffscale.theory as th


# ----------------------------------------------------------------------------- independent refs
def eq19_20_reference(N, p, m=1.0, ts=0.01):
    """K_cr/lambda from eqs. 19-20: first sign change of sin((N+1)t) - a sin(Nt) on a dense
    grid of (0, pi) (no knowledge of the bracket), refined by brentq."""
    a = math.exp(-p * ts)
    f = lambda t: math.sin((N + 1) * t) - a * math.sin(N * t)
    t = np.linspace(1e-9, math.pi - 1e-9, 200_001)
    v = np.sin((N + 1) * t) - a * np.sin(N * t)
    i = np.nonzero(np.sign(v[:-1]) != np.sign(v[1:]))[0][0]
    theta = brentq(f, t[i], t[i + 1], xtol=1e-15)
    mp_over = m * p / (1 - a) if p > 0 else m / ts
    return mp_over * math.sin(theta) / math.sin(N * theta)


def bisect_pole_gain(charpoly, k_lo=1e-3, k_hi=1e6, rel=1e-10):
    """First K on a geometric scan with max|roots| > 1, then bisection to rel tolerance."""
    unstable = lambda k: np.abs(np.roots(charpoly(k))).max() > 1 + 1e-11
    ks = np.geomspace(k_lo, k_hi, 600)
    j = next(i for i, k in enumerate(ks) if unstable(k))
    assert j > 0, "unstable already at the smallest gain"
    lo, hi = ks[j - 1], ks[j]
    while hi - lo > rel * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if unstable(mid) else (mid, hi)
    return 0.5 * (lo + hi)


def thrust_charpoly(lam, m, ts, N, p):
    """lam m p s^N (s - a) + K (1 - a), divided by p (p -> 0 limit), built by hand."""
    a = math.exp(-p * ts)
    c = (1 - a) / p if p > 0 else ts
    return lambda k: np.concatenate([lam * m * np.array([1.0, -a]), np.zeros(N)]) + \
        np.concatenate([np.zeros(N + 1), [k * c]])


def velocity_lag_plant_ss(tau, ts):
    """ZOH of x' = [[0,1],[0,-1/tau]] x + [0,1/tau] u, y = Z, via the augmented expm,
    returned as (num, den) of C (sI - Ad)^-1 Bd (computed with 2x2 algebra)."""
    A = np.array([[0.0, 1.0], [0.0, -1.0 / tau]])
    B = np.array([[0.0], [1.0 / tau]])
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2:] = A * ts, B * ts
    E = expm(M)
    Ad, Bd = E[:2, :2], E[:2, 2]
    den = np.poly(Ad)  # s^2 - tr s + det
    # C adj(sI - Ad) Bd with C = [1, 0]: adj row 0 = [s - Ad11, Ad01]
    num = np.array([Bd[0], -Ad[1, 1] * Bd[0] + Ad[0, 1] * Bd[1]])
    return num, den


def velocity_charpoly(lam, ts, N, tau):
    num, den = velocity_lag_plant_ss(tau, ts)
    return lambda k: np.concatenate([lam * den, np.zeros(N)]) + \
        np.concatenate([np.zeros(N + 1), k * num])


# ----------------------------------------------------------------------------- closed forms
@pytest.mark.parametrize("m,ts,lam", [(1.0, 0.01, 1.0), (0.42, 0.02, 3.7), (2.5, 1 / 30, 0.15),
                                      (1.0, 0.005, 12.0)])
def test_eq7_and_eq39_exact(m, ts, lam):
    assert th.critical_gain(lam, mass_kg=m, ts_s=ts) == pytest.approx(2 * m * lam / ts, rel=1e-12)
    assert th.critical_gain(lam, mass_kg=m, ts_s=ts, mode="velocity") == \
        pytest.approx(2 * lam / ts, rel=1e-12)
    # velocity mode ignores mass and drag
    assert th.critical_gain(lam, mass_kg=7.0, drag_per_s=3.0, ts_s=ts, mode="velocity") == \
        pytest.approx(2 * lam / ts, rel=1e-12)


@pytest.mark.parametrize("N", [1, 2, 3, 5, 10, 20])
@pytest.mark.parametrize("p", [0.1, 0.5, 2.0])
def test_eq19_20_independent(N, p):
    assert th.alpha_prediction(delay_steps=N, drag_per_s=p) == \
        pytest.approx(eq19_20_reference(N, p), rel=1e-6)
    assert th.critical_gain(2.0, mass_kg=1.3, ts_s=0.02, delay_steps=N, drag_per_s=p) == \
        pytest.approx(2.0 * eq19_20_reference(N, p, m=1.3, ts=0.02), rel=1e-6)


def test_reference_table():
    # eq. 20, m=1, Ts=0.01, p=0.5: K_cr/lambda = 200.000417 (N=0), 44.809796 (N=3), 15.264413 (N=10)
    alpha = th.alpha_prediction(mass_kg=1.0, ts_s=0.01, drag_per_s=0.5, delay_steps=[0, 3, 10])
    assert np.round(alpha, 1).tolist() == [200.0, 44.8, 15.3]
    assert alpha == pytest.approx([200.000417, 44.809796, 15.264413], rel=1e-7)
    # velocity mode, first-order inner loop tau=0.05 s, Ts=0.01 s: 206.8918 (N=0), 31.5024 (N=3)
    av = th.alpha_prediction(ts_s=0.01, mode="velocity", tau_s=0.05, delay_steps=np.array([0, 3]))
    assert av == pytest.approx([206.891800, 31.502356], rel=1e-7)


def test_no_drag_delay_closed_form():
    # p = 0: eq. 19 is sin((N+1)t) = sin(Nt) -> t = pi/(2N+1)
    for N in (1, 4, 9):
        t = math.pi / (2 * N + 1)
        ref = math.sin(t) / (0.01 * math.sin(N * t))
        assert th.alpha_prediction(delay_steps=N) == pytest.approx(ref, rel=1e-12)
        assert th.alpha_prediction(delay_steps=N, mode="velocity") == pytest.approx(ref, rel=1e-12)


# ----------------------------------------------------------------------------- pole checks
@pytest.mark.parametrize("N,p,m,ts,lam", [(0, 0.5, 1.0, 0.01, 1.0), (1, 0.1, 1.5, 0.02, 2.0),
                                          (3, 2.0, 1.0, 0.01, 0.7), (5, 0.5, 0.8, 0.01, 1.0),
                                          (10, 0.0, 1.0, 0.01, 3.0), (20, 2.0, 1.0, 0.005, 1.0)])
def test_thrust_matches_pole_bisection(N, p, m, ts, lam):
    k = th.critical_gain(lam, mass_kg=m, ts_s=ts, delay_steps=N, drag_per_s=p)
    assert bisect_pole_gain(thrust_charpoly(lam, m, ts, N, p)) == pytest.approx(k, rel=1e-6)
    # the general frequency-sweep helper agrees too
    num, den = th.plant_polynomials(lam, mass_kg=m, ts_s=ts, drag_per_s=p)
    assert th.critical_gain_from_plant(num, den, N) == pytest.approx(k, rel=1e-9)


@pytest.mark.parametrize("tau", [0.01, 0.05, 0.2])
@pytest.mark.parametrize("N", [0, 1, 3, 8])
def test_velocity_lag_matches_pole_bisection(tau, N):
    lam, ts = 1.7, 0.01
    k = th.critical_gain(lam, ts_s=ts, delay_steps=N, mode="velocity", tau_s=tau)
    assert bisect_pole_gain(velocity_charpoly(lam, ts, N, tau)) == pytest.approx(k, rel=1e-6)


@pytest.mark.parametrize("tau,ts", [(0.05, 0.01), (1e-3, 0.01), (20.0, 0.01), (3e4, 0.02)])
def test_discretize_velocity_lag_matches_expm(tau, ts):
    num, den = th.discretize_velocity_lag(tau, ts)
    num_ss, den_ss = velocity_lag_plant_ss(tau, ts)
    np.testing.assert_allclose(den, den_ss, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(num, num_ss, rtol=1e-6)
    assert np.polyval(num, 1.0) / np.polyval(np.polyder(den), 1.0) == pytest.approx(ts)  # DC slope


def test_velocity_lag_limits():
    # tau -> 0: the ideal inner loop, eq. 39
    assert th.alpha_prediction(mode="velocity", tau_s=1e-7) == pytest.approx(200.0, rel=1e-4)
    # tau -> inf: crossover -> 0, phase margin 1/sqrt(K tau) vs lag (N + 1/2) Ts sqrt(K/tau)
    # => K_cr -> 2 / ((2N + 1) Ts)
    for N in (0, 1, 3, 10):
        assert th.alpha_prediction(mode="velocity", tau_s=1e4, delay_steps=N) == \
            pytest.approx(2 / ((2 * N + 1) * 0.01), rel=1e-4)


# ----------------------------------------------------------------------------- paper observations
def test_linear_in_scale():
    for kw in (dict(), dict(delay_steps=7, drag_per_s=0.5, mass_kg=1.2),
               dict(mode="velocity", tau_s=0.05, delay_steps=3)):
        a = th.alpha_prediction(**kw)
        for lam in (0.05, 0.3, 1.0, 7.5, 120.0):
            assert th.critical_gain(lam, **kw) == pytest.approx(a * lam, rel=1e-14)


@pytest.mark.parametrize("kw", [dict(drag_per_s=0.0), dict(drag_per_s=0.5), dict(drag_per_s=2.0),
                                dict(mode="velocity"), dict(mode="velocity", tau_s=0.05)])
def test_kcr_decreases_with_delay(kw):  # paper observation 3
    a = th.alpha_prediction(delay_steps=np.arange(0, 50), **kw)
    assert a.shape == (50,) and np.all(np.diff(a) < 0)


def test_drag_sensitivity_observation2():
    """Paper obs. 2 with m=1, Ts=0.01, (1/2) rho C_D A = 0.5 => p = rho C_D A |v|/m = |v| in [0, 2].

    It holds at N = 0 (the change is second order, (p Ts)^2/12 = 3.3e-5), but for N >= 1 the
    change is first order in p Ts: N = 1 has the exact closed form K_cr/lambda = m p / (1 - a),
    so 1.0 % between p = 0 and 2; it grows with N (~43 % at N = 49).  The paper's "< 0.1 % for
    N < 50" is not reproduced; only "weakens as N decreases" is."""
    ps = np.linspace(0.0, 2.0, 21)
    change = []
    for N in range(50):
        k = np.array([th.alpha_prediction(delay_steps=N, drag_per_s=p) for p in ps])
        change.append((k.max() - k.min()) / k.min())
    change = np.array(change)
    assert change[0] < 1e-3 and change[0] == pytest.approx(0.02**2 / 12, rel=1e-3)
    assert change[1] == pytest.approx(2 / (1 - math.exp(-0.02)) / 100 - 1, rel=1e-9)
    assert np.all(np.diff(change) > 0)  # weakens as N decreases
    assert 0.3 < change[49] < 0.6


# ----------------------------------------------------------------------------- validation
@pytest.mark.parametrize("name,val", [("scale", 0.0), ("scale", -1.0), ("scale", float("nan")),
                                      ("mass_kg", 0.0), ("ts_s", -0.01), ("ts_s", "0.01"),
                                      ("delay_steps", -1), ("delay_steps", 1.5),
                                      ("delay_steps", True), ("delay_steps", "3"),
                                      ("drag_per_s", -0.1), ("tau_s", -0.05),
                                      ("mode", "attitude")])
def test_bad_input_raises(name, val):
    kw = dict(scale=1.0, mass_kg=1.0, ts_s=0.01, delay_steps=0, drag_per_s=0.0,
              mode="velocity" if name == "tau_s" else "thrust", tau_s=0.0)
    kw[name] = val
    scale = kw.pop("scale")
    with pytest.raises(ValueError, match=name):
        th.critical_gain(scale, **kw)


def test_tau_in_thrust_mode_rejected_and_integral_float_delay_ok():
    with pytest.raises(ValueError, match="tau_s"):
        th.critical_gain(1.0, tau_s=0.05)
    assert th.critical_gain(1.0, delay_steps=3.0) == th.critical_gain(1.0, delay_steps=3)
    with pytest.raises(ValueError, match="delay_steps"):
        th.alpha_prediction(delay_steps=[0, -2])


# ----------------------------------------------------------------------------- poles, locus, plot
def test_closed_loop_poles_eq7():
    poles = th.closed_loop_poles(200.0, 1.0)
    assert poles.shape == (1,) and poles[0] == pytest.approx(-1.0, abs=1e-12)
    assert th.closed_loop_poles(0.0, 1.0, delay_steps=4, drag_per_s=0.5).shape == (5,)


@pytest.mark.parametrize("kw,order", [(dict(delay_steps=5, drag_per_s=0.5), 6),
                                      (dict(delay_steps=0), 1),
                                      (dict(mode="velocity", tau_s=0.05, delay_steps=3), 5)])
def test_root_locus_map(kw, order):
    loc = th.root_locus_map(2.0, **kw)
    assert loc.gains.ndim == 1 and loc.poles.shape == (loc.gains.size, order)
    assert loc.poles.dtype.kind == "c"
    assert loc.k_cr == pytest.approx(th.critical_gain(2.0, **kw))
    assert abs(np.abs(loc.critical_poles).max() - 1.0) < 1e-6
    i = int(np.argmin(np.abs(loc.gains - loc.k_cr)))
    assert abs(np.abs(loc.poles[i]).max() - 1.0) < 1e-6
    assert np.all(np.abs(loc.poles[loc.gains < 0.99 * loc.k_cr]) <= 1 + 1e-9)
    assert np.any(np.abs(loc.poles[loc.gains > 1.01 * loc.k_cr]) > 1)
    custom = th.root_locus_map(1.0, gains=[0.0, 10.0, 20.0], **kw)
    assert custom.poles.shape == (3, order)


def test_root_locus_plot(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = th.root_locus_plot(scale=1.0, delay_steps=5, drag_per_s=0.5)
    assert "K_{cr}" in ax.get_title()
    fig.savefig(tmp_path / "locus.png")
    plt.close(fig)
    fig2, ax2 = plt.subplots()
    out = th.root_locus_plot(th.root_locus_map(1.0), ax=ax2)
    assert out == (fig2, ax2)
    plt.close(fig2)


def test_import_is_light():
    code = ("import sys, diffscale.theory as t; t.critical_gain(1.0, delay_steps=3); "
            "bad = [m for m in ('jax', 'matplotlib') if m in sys.modules]; "
            "assert not bad, bad")
    env = dict(os.environ, PYTHONPATH=str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=60)


def test_docstring_examples():
    import doctest
    import matplotlib
    matplotlib.use("Agg")
    res = doctest.testmod(th, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert res.attempted > 5 and res.failed == 0
