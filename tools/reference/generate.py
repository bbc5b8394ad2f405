#!/usr/bin/env python3
"""Independent golden-value reference for the nanotrack control crate.

Everything here is computed from first principles (the paper, as resolved by
shared/reference/paper-notes.md) with numpy / scipy / python-control. Nothing
is taken from the Rust code.

Units: loop signals in micrometres (um), actuator command in ampere (A).

Outputs (paths relative to the repository root):
  control/tests/fixtures/reference.json        controller/plant/loop values
  control/tests/fixtures/welch_reference.json  Welch PSD golden values
  control/tests/fixtures/welch_input.npy       Welch input signal (float64)

The script is deterministic: no clocks, no unseeded randomness.
"""

import json
import math
import os
import sys

import numpy as np
import scipy
import scipy.linalg
import scipy.optimize
import scipy.signal
import control

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.normpath(os.path.join(HERE, "..", ".."))
FIXTURES = os.path.join(REPO, "control", "tests", "fixtures")

# ---------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------
FS = 20000.0
T = 1.0 / FS
TWO_PI = 2.0 * math.pi

FREQS_HZ = [1, 5, 10, 30, 50, 60, 100, 150, 200, 270, 300, 500, 1000, 2000,
            2250, 2350, 2550, 2750, 3000, 4500, 5000, 7000, 9000, 9900]
FREQS_HZ = [float(f) for f in FREQS_HZ]

G_P = 0.21e6                    # um / (A s^2)
MODES = [  # (zeta, f_hz, p)  -- f kept with its printed sign ("literal")
    (0.030, 2250.0, +1),
    (0.090, -2350.0, -1),
    (0.020, 2750.0, +1),
    (0.003, 4500.0, +1),
]
LOWPASS_HZ = [5500.0, 11000.0]
DELAY_S = T

M_TILDE = 4.3 / 1.24 * 1e-6     # A s^2 / um
GAMMA = 3.0

PID_DESIGNS = {"pid_60": 60.0, "pid_30": 30.0}
PID_PRINTED = {
    "pid_m": dict(Kp=5.64, Ki=1.38e3, Kd=7.7e-3, Kt=1.52e-4),
    "pid_m_unstable": dict(Kp=5.64, Ki=1.38e4, Kd=7.7e-3, Kt=1.52e-4),
}
NOTCHES = {  # eta, zeta, f_hz
    "notch1": dict(eta=0.05, zeta=0.2, f_hz=2550.0),
    "notch2": dict(eta=0.1, zeta=0.5, f_hz=5000.0),
}
PEAKS = {  # d_p, zeta_p, f_hz, zeros
    "peak1": dict(d_p=10.0, zeta_p=0.005, f_hz=100.0, zeros="lhp"),
    "peak2": dict(d_p=10.0, zeta_p=0.005, f_hz=150.0, zeros="lhp"),
    "peak1_rhp": dict(d_p=10.0, zeta_p=0.005, f_hz=100.0, zeros="rhp"),
    "peak2_rhp": dict(d_p=10.0, zeta_p=0.005, f_hz=150.0, zeros="rhp"),
}
LOOPS = {
    "C_30": ["pid_30"],
    "C_60": ["pid_60"],
    "C_m": ["pid_m", "notch1", "notch2"],
    "C_mp": ["pid_m", "notch1", "notch2", "peak1", "peak2"],
    "C_m_unstable": ["pid_m_unstable", "notch1", "notch2"],
    "C_mp_rhp": ["pid_m", "notch1", "notch2", "peak1_rhp", "peak2_rhp"],
}

GRID_F_MIN = 0.1
GRID_F_MAX = 9999.0
GRID_N = 200001
BRENT_XTOL = 1e-12
PADE_ORDER = 5
S_FREQS = [50.0, 100.0, 150.0]


def check(cond, msg):
    if not cond:
        raise AssertionError(msg)


# ---------------------------------------------------------------------------
# Blocks: continuous biquads num/den = [s^2, s^1, s^0]
# ---------------------------------------------------------------------------
def pid_gains_from_design(fc_hz):
    wc = TWO_PI * fc_hz
    return dict(
        Kp=M_TILDE * wc ** 2 / GAMMA,
        Ki=M_TILDE * (wc / GAMMA) ** 3,
        Kd=M_TILDE * wc,
        Kt=1.0 / (wc * GAMMA),
    )


def pid_biquad(g):
    Kp, Ki, Kd, Kt = g["Kp"], g["Ki"], g["Kd"], g["Kt"]
    num = [Kp * Kt + Kd, Kp + Ki * Kt, Ki]
    den = [Kt, 1.0, 0.0]
    return num, den


def notch_biquad(p):
    w = TWO_PI * p["f_hz"]
    num = [1.0, 2.0 * p["zeta"] * p["eta"] * w, w * w]
    den = [1.0, 2.0 * p["zeta"] * w, w * w]
    return num, den


def peak_biquad(p):
    w = TWO_PI * p["f_hz"]
    sgn = {"lhp": 1.0, "rhp": -1.0}[p["zeros"]]
    num = [1.0, 2.0 * sgn * p["zeta_p"] * w, w * w]
    den = [1.0, 2.0 * (p["zeta_p"] / p["d_p"]) * w, w * w]
    return num, den


def eval_s(num, den, s):
    return np.polyval(num, s) / np.polyval(den, s)


def eval_zinv(b, a, z):
    """H(z) = (b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2)."""
    zi = 1.0 / z
    return (b[0] + b[1] * zi + b[2] * zi * zi) / (a[0] + a[1] * zi + a[2] * zi * zi)


def real_poly_from_roots(roots):
    c = np.poly(roots)
    check(np.max(np.abs(c.imag)) <= 1e-12 * np.max(np.abs(c)), "complex poly")
    return c.real


def matched(num, den, is_pid, Ki=None):
    """Matched pole-zero transform of a biquad, by hand."""
    zs = np.roots(num)
    ps = np.roots(den)
    check(len(zs) == 2 and len(ps) == 2, "biquad expected")
    zz = np.exp(zs * T)
    zp = np.exp(ps * T)
    bz = real_poly_from_roots(zz)      # monic [1, -(z1+z2), z1 z2]
    az = real_poly_from_roots(zp)      # monic [1, -(p1+p2), p1 p2]
    if not is_pid:
        # DC gain match: H(z=1) = H(s=0)
        hs0 = num[2] / den[2]
        k = hs0 * np.polyval(az, 1.0) / np.polyval(bz, 1.0)
    else:
        # One pole exactly at z = 1 (from s = 0); match the integrator
        # residue: lim_{z->1} (z-1)/T * k (z-z1)(z-z2)/((z-1)(z-p2)) = Ki
        i0 = int(np.argmin(np.abs(ps)))
        check(abs(ps[i0]) == 0.0, "PID pole at s=0 expected")
        p2 = zp[1 - i0].real
        az = np.array([1.0, -(1.0 + p2), p2])   # exactly (z-1)(z-p2)
        k = Ki * T * (1.0 - p2) / np.polyval(bz, 1.0)
    b = k * bz
    return list(map(float, b)), list(map(float, az))


def tustin_by_hand(num, den):
    w0 = math.sqrt(num[2] / num[0])
    c = w0 / math.tan(w0 * T / 2.0)
    # s = c (z-1)/(z+1); multiply through by (z+1)^2; coefficients of z^2, z, 1
    # which equal the coefficients of 1, z^-1, z^-2.
    zm2 = np.array([1.0, -2.0, 1.0])   # (z-1)^2
    zmp = np.array([1.0, 0.0, -1.0])   # (z-1)(z+1)
    zp2 = np.array([1.0, 2.0, 1.0])    # (z+1)^2

    def sub(p):
        return p[0] * c * c * zm2 + p[1] * c * zmp + p[2] * zp2

    B = sub(num)
    A = sub(den)
    return list(map(float, B / A[0])), list(map(float, A / A[0])), w0


def tustin_control(num, den, w0):
    sysc = control.tf(num, den)
    sysd = control.sample_system(sysc, T, method="tustin", prewarp_frequency=w0)
    bn = np.atleast_1d(np.squeeze(sysd.num[0][0])).astype(float)
    ad = np.atleast_1d(np.squeeze(sysd.den[0][0])).astype(float)
    bn = np.concatenate([np.zeros(3 - len(bn)), bn])
    ad = np.concatenate([np.zeros(3 - len(ad)), ad])
    return bn / ad[0], ad / ad[0]


# ---------------------------------------------------------------------------
# Plant
# ---------------------------------------------------------------------------
def plant_cont(s, variant="literal", delay=True):
    s = np.asarray(s, dtype=complex)
    h = G_P / s ** 2
    for zeta, f, p in MODES:
        w = TWO_PI * f
        if variant == "abs":
            w = abs(w)
        sec = w * w / (s * s + 2.0 * zeta * w * s + w * w)
        h = h * sec ** p
    for f in LOWPASS_HZ:
        w = TWO_PI * f
        h = h * w / (s + w)
    if delay:
        h = h * np.exp(-DELAY_S * s)
    return h


def ss_second_order(w, zeta):
    """w^2/(s^2 + 2 zeta w s + w^2), states x1 = y, x2 = y'/w (scaled)."""
    A = np.array([[0.0, w], [-w, -2.0 * zeta * w]])
    B = np.array([[0.0], [w]])
    C = np.array([[1.0, 0.0]])
    D = np.array([[0.0]])
    return A, B, C, D


def plant_sections(variant="literal"):
    """Well-conditioned series sections of the rational part of P(s)."""
    secs = []
    # mass line G_p/s^2: x1 = y, x2 = y'/a, a = sqrt(G_p)
    a = math.sqrt(G_P)
    secs.append(("mass", np.array([[0.0, a], [0.0, 0.0]]), np.array([[0.0], [a]]),
                 np.array([[1.0, 0.0]]), np.array([[0.0]])))
    poles = [(z, TWO_PI * f) for z, f, p in MODES if p == +1]
    zeros = [(z, TWO_PI * f) for z, f, p in MODES if p == -1]
    if variant == "abs":
        poles = [(z, abs(w)) for z, w in poles]
        zeros = [(z, abs(w)) for z, w in zeros]
    check(len(zeros) == 1, "one zero pair expected")
    # pair the zero pair with the first pole pair: proper biquad
    #   k (s^2 + 2 z2 w2 s + w2^2)/(s^2 + 2 z1 w1 s + w1^2), k = w1^2/w2^2
    z1, w1 = poles[0]
    z2, w2 = zeros[0]
    A, B, _, _ = ss_second_order(w1, z1)
    k = w1 * w1 / (w2 * w2)
    C = k * np.array([[(w2 * w2 - w1 * w1) / (w1 * w1),
                       (2.0 * z2 * w2 - 2.0 * z1 * w1) / w1]])
    D = np.array([[k]])
    secs.append(("mode1_over_mode2", A, B, C, D))
    for zeta, w in poles[1:]:
        A, B, C, D = ss_second_order(w, zeta)
        secs.append(("mode_%g" % (w / TWO_PI), A, B, C, D))
    for f in LOWPASS_HZ:
        w = TWO_PI * f
        secs.append(("lp_%g" % f, np.array([[-w]]), np.array([[w]]),
                     np.array([[1.0]]), np.array([[0.0]])))
    return secs


def plant_ss(variant="literal"):
    sys_ = None
    for _, A, B, C, D in plant_sections(variant):
        sec = control.ss(A, B, C, D)
        sys_ = sec if sys_ is None else control.series(sys_, sec)
    return sys_


def ss_freqresp(A, B, C, D, pts, chunk=20000):
    """H(p) = C (p I - A)^-1 B + D at points p (s or z), batched solves."""
    pts = np.atleast_1d(np.asarray(pts, dtype=complex))
    n = A.shape[0]
    out = np.empty(pts.shape, dtype=complex)
    I = np.eye(n)
    Bc = B[:, 0].astype(complex)
    Cr = C[0, :]
    for i in range(0, len(pts), chunk):
        p = pts[i:i + chunk]
        M = p[:, None, None] * I[None, :, :] - A[None, :, :]
        x = np.linalg.solve(M, np.broadcast_to(Bc, (len(p), n))[:, :, None])[:, :, 0]
        out[i:i + chunk] = x @ Cr + D[0, 0]
    return out


# ---------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------
def resp(h):
    h = np.asarray(h, dtype=complex)
    return {
        "mag_db": [float(v) for v in 20.0 * np.log10(np.abs(h))],
        "phase_deg": [float(v) for v in np.degrees(np.angle(h))],
        "re": [float(v) for v in h.real],
        "im": [float(v) for v in h.imag],
    }


def jw(f):
    return 1j * TWO_PI * np.asarray(f, dtype=float)


def zw(f):
    return np.exp(1j * TWO_PI * np.asarray(f, dtype=float) * T)


def wrap_deg(a):
    """Wrap to (-180, 180]."""
    a = math.fmod(a, 360.0)
    if a <= -180.0:
        a += 360.0
    elif a > 180.0:
        a -= 360.0
    return a


def fnum(x):
    if x is None:
        return None
    x = float(x)
    if not math.isfinite(x):
        return None
    return x


# ---------------------------------------------------------------------------
# Loop figures
# ---------------------------------------------------------------------------
def sign_change_brackets(f, g):
    s = np.sign(g)
    idx = np.nonzero(s[:-1] * s[1:] < 0)[0]
    exact = np.nonzero(g == 0.0)[0]
    return idx, exact


def loop_figures(Lfun, grid, Lgrid):
    """Lfun: scalar f_hz -> complex L. Lgrid: L on grid."""
    out = {}

    # gain crossovers |L| = 1
    g = np.log(np.abs(Lgrid))
    idx, exact = sign_change_brackets(grid, g)
    gc = [float(grid[i]) for i in exact]
    for i in idx:
        r = scipy.optimize.brentq(lambda f: math.log(abs(Lfun(f))),
                                  grid[i], grid[i + 1], xtol=BRENT_XTOL, maxiter=500)
        gc.append(float(r))
    gc.sort()
    gcl = []
    for f in gc:
        pm = 180.0 + wrap_deg(math.degrees(np.angle(Lfun(f))))
        # informational: the same margin wrapped to (-180, 180] (pm is in (0, 360])
        gcl.append({"hz": f, "phase_margin_deg": pm, "phase_margin_signed_deg": wrap_deg(pm)})
    out["gain_crossovers_hz"] = gc
    out["gain_crossovers"] = gcl
    if gcl:
        best = min(gcl, key=lambda d: d["phase_margin_deg"])
        out["crossover_hz"] = best["hz"]
        out["phase_margin_deg"] = best["phase_margin_deg"]
        out["phase_margin_signed_deg"] = best["phase_margin_signed_deg"]
    else:
        out["phase_margin_signed_deg"] = None
        out["crossover_hz"] = None
        out["phase_margin_deg"] = None

    # phase crossovers: Im L = 0, Re L < 0
    g = Lgrid.imag
    idx, exact = sign_change_brackets(grid, g)
    cand = [float(grid[i]) for i in exact]
    for i in idx:
        r = scipy.optimize.brentq(lambda f: Lfun(f).imag, grid[i], grid[i + 1],
                                  xtol=BRENT_XTOL, maxiter=500)
        cand.append(float(r))
    cand.sort()
    pcs = []
    for f in cand:
        L = Lfun(f)
        if L.real < 0.0:
            pcs.append({"hz": f, "gain_margin_db": float(-20.0 * math.log10(abs(L)))})
    out["phase_crossovers"] = pcs
    if pcs:
        best = min(pcs, key=lambda d: abs(d["gain_margin_db"]))
        out["gain_margin_db"] = best["gain_margin_db"]
        out["gain_margin_hz"] = best["hz"]
    else:
        out["gain_margin_db"] = None
        out["gain_margin_hz"] = None

    # modulus margin min |1 + L|
    m = np.abs(1.0 + Lgrid)
    i = int(np.argmin(m))
    lo = grid[max(i - 1, 0)]
    hi = grid[min(i + 1, len(grid) - 1)]
    res = scipy.optimize.minimize_scalar(lambda f: abs(1.0 + Lfun(f)), bounds=(lo, hi),
                                         method="bounded",
                                         options={"xatol": 1e-12, "maxiter": 1000})
    mm = float(min(res.fun, m[i]))
    mm_hz = float(res.x if res.fun <= m[i] else grid[i])
    out["modulus_margin"] = mm
    out["modulus_margin_hz"] = mm_hz
    out["s_peak_db"] = float(-20.0 * math.log10(mm))
    out["s_peak_hz"] = mm_hz

    # lowest |S| = 0 dB crossing, i.e. |1 + L| = 1
    g = np.log(m)
    idx, exact = sign_change_brackets(grid, g)
    cands = [float(grid[i]) for i in exact]
    if len(idx):
        i = idx[0]
        cands.append(float(scipy.optimize.brentq(
            lambda f: math.log(abs(1.0 + Lfun(f))), grid[i], grid[i + 1],
            xtol=BRENT_XTOL, maxiter=500)))
    out["s_unity_hz"] = min(cands) if cands else None

    out["sensitivity_db"] = {
        "%g" % f: float(-20.0 * math.log10(abs(1.0 + Lfun(f)))) for f in S_FREQS}
    return out


def closed_loop_eigs(Lss):
    cl = control.feedback(Lss, 1, sign=-1)
    return np.linalg.eigvals(np.asarray(cl.A))


def pole_summary(eigs, discrete):
    order = np.lexsort((eigs.imag, eigs.real))
    e = eigs[order]
    if discrete:
        worst = float(np.max(np.abs(e)))
        stable = bool(worst < 1.0)
    else:
        worst = float(np.max(e.real))
        stable = bool(worst < 0.0)
    return {"stable": stable, "worst_pole": worst,
            "poles_re": [float(v) for v in e.real],
            "poles_im": [float(v) for v in e.imag]}


# ---------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------
def main():
    os.makedirs(FIXTURES, exist_ok=True)
    fr = np.array(FREQS_HZ)

    # ---- blocks -----------------------------------------------------------
    block_params = {}
    biquads = {}
    for name, fc in PID_DESIGNS.items():
        g = pid_gains_from_design(fc)
        block_params[name] = dict(kind="pid", design_fc_hz=fc, **g)
        biquads[name] = pid_biquad(g)
    for name, g in PID_PRINTED.items():
        block_params[name] = dict(kind="pid", **g)
        biquads[name] = pid_biquad(g)
    for name, p in NOTCHES.items():
        block_params[name] = dict(kind="notch", **p)
        biquads[name] = notch_biquad(p)
    for name, p in PEAKS.items():
        block_params[name] = dict(kind="peak", **p)
        biquads[name] = peak_biquad(p)

    blocks = {}
    disc = {}
    for name, (num, den) in biquads.items():
        is_pid = block_params[name]["kind"] == "pid"
        bm, am = matched(num, den, is_pid, block_params[name].get("Ki"))
        bt, at, w0 = tustin_by_hand(num, den)

        # cross-check tustin against python-control
        bc, ac = tustin_control(num, den, w0)
        scale = max(1.0, max(abs(v) for v in bt + at))
        err = max(np.max(np.abs(np.array(bt) - bc)), np.max(np.abs(np.array(at) - ac)))
        check(err <= 1e-12 * scale, "tustin mismatch %s: %g" % (name, err))

        # cross-checks of the matched transform
        zc = np.exp(np.roots(num) * T)
        pc = np.exp(np.roots(den) * T)
        check(np.allclose(np.sort_complex(np.roots(bm)), np.sort_complex(zc), rtol=1e-12, atol=1e-14),
              "matched zeros %s" % name)
        check(np.allclose(np.sort_complex(np.roots(am)), np.sort_complex(pc), rtol=1e-12, atol=1e-9),
              "matched poles %s" % name)
        if is_pid:
            Ki = block_params[name]["Ki"]
            # symmetric limit (z-1)/T C(z) at z = 1 +- eps, O(eps^2) accurate
            eps = 1e-6
            r = 0.5 * sum(e / T * eval_zinv(bm, am, 1.0 + e) for e in (eps, -eps))
            check(abs(r - Ki) <= 1e-6 * Ki, "PID residue %s: %r vs %r" % (name, r, Ki))
            with np.errstate(divide="ignore", invalid="ignore"):
                cm = control.sample_system(control.tf(num, den), T, method="matched")
            lib_ok = bool(np.all(np.isfinite(np.asarray(cm.num[0][0], dtype=float))))
            print("  %-15s python-control 'matched' numerator finite: %s" % (name, lib_ok))
        else:
            check(abs(eval_zinv(bm, am, 1.0) - num[2] / den[2]) <= 1e-12 * abs(num[2] / den[2]),
                  "DC match %s" % name)
            cm = control.sample_system(control.tf(num, den), T, method="matched")
            b_lib = np.asarray(cm.num[0][0], dtype=float)
            a_lib = np.asarray(cm.den[0][0], dtype=float)
            b_lib, a_lib = b_lib / a_lib[0], a_lib / a_lib[0]
            check(np.allclose(b_lib, bm, rtol=1e-9, atol=1e-12) and
                  np.allclose(a_lib, am, rtol=1e-9, atol=1e-12),
                  "python-control matched disagrees for %s" % name)

        disc[name] = (bm, am, bt, at)
        blocks[name] = {
            "params": block_params[name],
            "continuous": {"num": [float(v) for v in num], "den": [float(v) for v in den]},
            "matched": {"b": bm, "a": am},
            "tustin": {"b": bt, "a": at, "prewarp_rad_s": float(w0)},
            "response": {
                "continuous": resp(eval_s(num, den, jw(fr))),
                "matched": resp(eval_zinv(bm, am, zw(fr))),
                "tustin": resp(eval_zinv(bt, at, zw(fr))),
            },
        }

    # ---- plant -------------------------------------------------------------
    Pss = plant_ss("literal")
    Ac, Bc, Cc, Dc = (np.asarray(Pss.A), np.asarray(Pss.B), np.asarray(Pss.C), np.asarray(Pss.D))
    # check the realisation against the product formula
    hc_ss = ss_freqresp(Ac, Bc, Cc, Dc, jw(fr))
    hc_tf = plant_cont(jw(fr), "literal", delay=False)
    check(np.max(np.abs(hc_ss / hc_tf - 1.0)) < 1e-10, "plant realisation mismatch")
    Pss_abs = plant_ss("abs")
    hc_abs_ss = ss_freqresp(np.asarray(Pss_abs.A), np.asarray(Pss_abs.B), np.asarray(Pss_abs.C),
                            np.asarray(Pss_abs.D), jw(fr))
    check(np.max(np.abs(hc_abs_ss / plant_cont(jw(fr), "abs", delay=False) - 1.0)) < 1e-10,
          "abs plant realisation mismatch")

    Ad, Bd, Cd, Dd, _ = scipy.signal.cont2discrete((Ac, Bc, Cc, Dc), T, method="zoh")
    Pzoh_ctrl = control.sample_system(Pss, T, method="zoh")
    check(np.allclose(np.asarray(Pzoh_ctrl.A), Ad, rtol=1e-12, atol=1e-15) and
          np.allclose(np.asarray(Pzoh_ctrl.B), Bd, rtol=1e-12, atol=1e-15),
          "scipy vs python-control zoh mismatch")
    hz = ss_freqresp(Ad, Bd, Cd, Dd, zw(fr))
    # independent cross-check 1: the ZOH frequency response equals the aliasing sum
    #   P_zoh(e^{jwT}) = 1/T sum_k P(j w_k) (1 - e^{-j w_k T})/(j w_k),  w_k = w + k 2 pi fs
    # (terms decay like k^-10 here, so a finite sum is exact to rounding)
    kk = np.arange(-4000, 4001)
    hz_alias = np.empty_like(hz)
    for i, f in enumerate(fr):
        sk = 1j * (TWO_PI * f + kk * TWO_PI * FS)
        hz_alias[i] = np.sum(plant_cont(sk, "literal", False) * (1.0 - np.exp(-sk * T)) / sk) / T
    alias_err = float(np.max(np.abs(hz_alias / hz - 1.0)))
    print("  ZOH plant vs aliasing-sum formula: max rel diff %.2e" % alias_err)
    check(alias_err < 1e-9, "ZOH plant aliasing cross-check failed")
    # informational: ZOH of one big tf (python-control's tf -> ss) is badly conditioned
    Ptf = control.tf([G_P], [1.0, 0.0, 0.0])
    for zeta, f, p in MODES:
        w = TWO_PI * f
        sec = control.tf([w * w], [1.0, 2.0 * zeta * w, w * w])
        Ptf = Ptf * (sec if p == 1 else 1 / sec)
    for f in LOWPASS_HZ:
        w = TWO_PI * f
        Ptf = Ptf * control.tf([w], [1.0, w])
    Ptf_d = control.sample_system(Ptf, T, method="zoh")
    hz_alt = np.array([complex(Ptf_d(z)) for z in zw(fr)])
    print("  (info) ZOH of the single high-order tf instead: max rel diff %.2e "
          "-- do not discretise the plant as one tf" % float(np.max(np.abs(hz_alt / hz - 1.0))))

    cont_poles = np.linalg.eigvals(Ac)
    zoh_poles = np.exp(cont_poles * T)
    zoh_eigs = np.linalg.eigvals(Ad)
    # eigenvalues of Ad are the exact map exp(p T); the double pole z = 1 is defective
    for p in zoh_poles:
        check(np.min(np.abs(zoh_eigs - p)) < 1e-6, "zoh pole mismatch")
    order = np.lexsort((zoh_poles.imag, zoh_poles.real))
    zoh_poles = zoh_poles[order]

    plant = {
        "note": "zoh of the rational part (no delay); zoh poles are exp(p_k T) of the continuous "
                "poles (equal to eig(Ad)), sorted by (re, im)",
        "literal": {
            "continuous": resp(plant_cont(jw(fr), "literal", True)),
            "continuous_no_delay": resp(hc_tf),
            "zoh": resp(hz),
            "zoh_poles_re": [float(v) for v in zoh_poles.real],
            "zoh_poles_im": [float(v) for v in zoh_poles.imag],
        },
        "abs": {"continuous": resp(plant_cont(jw(fr), "abs", True))},
    }

    # ---- loops -------------------------------------------------------------
    grid = np.geomspace(GRID_F_MIN, GRID_F_MAX, GRID_N)
    P_grid_c = plant_cont(jw(grid), "literal", True)
    P_grid_d = ss_freqresp(Ad, Bd, Cd, Dd, zw(grid)) / zw(grid)   # with z^-1

    def Cc_fun(names, f):
        h = 1.0 + 0j
        for n in names:
            num, den = biquads[n]
            h = h * eval_s(num, den, jw(f))
        return h

    def Cd_fun(names, f):
        h = 1.0 + 0j
        for n in names:
            bm, am = disc[n][0], disc[n][1]
            h = h * eval_zinv(bm, am, zw(f))
        return h

    def Pd_scalar(f):
        z = complex(zw(f))
        return complex(ss_freqresp(Ad, Bd, Cd, Dd, [z])[0]) / z

    # Pade delay, built in scaled time (x = sT) for conditioning; identical to control.pade(T, 5)
    pn1, pd1 = control.pade(1.0, PADE_ORDER)
    pade_unit = control.ss(control.tf(pn1, pd1))
    pade_ss = control.ss(np.asarray(pade_unit.A) / T, np.asarray(pade_unit.B) / T,
                         np.asarray(pade_unit.C), np.asarray(pade_unit.D))
    pnT, pdT = control.pade(T, PADE_ORDER)
    tp = jw(np.array([10.0, 1000.0, 5000.0, 9000.0]))
    hp1 = ss_freqresp(np.asarray(pade_ss.A), np.asarray(pade_ss.B), np.asarray(pade_ss.C),
                      np.asarray(pade_ss.D), tp)
    hp2 = np.polyval(pnT, tp) / np.polyval(pdT, tp)
    check(np.max(np.abs(hp1 - hp2)) < 1e-9, "pade scaling mismatch")

    delay_ss = control.ss(control.tf([1.0], [1.0, 0.0], T))
    Pzoh_ss = control.ss(Ad, Bd, Cd, Dd, T)

    loops = {}
    Lc_fr = {}
    Ld_fr = {}
    for lname, names in LOOPS.items():
        Lc_grid = Cc_fun(names, grid) * P_grid_c
        Ld_grid = Cd_fun(names, grid) * P_grid_d

        def Lc(f, names=names):
            return complex(Cc_fun(names, f) * plant_cont(jw(f), "literal", True))

        def Ld(f, names=names):
            return complex(Cd_fun(names, f)) * Pd_scalar(f)

        figc = loop_figures(Lc, grid, Lc_grid)
        figd = loop_figures(Ld, grid, Ld_grid)

        # closed-loop poles, continuous (Pade 5)
        Lss_c = None
        for n in names:
            num, den = biquads[n]
            sec = control.ss(control.tf(num, den))
            Lss_c = sec if Lss_c is None else control.series(Lss_c, sec)
        Lss_c = control.series(Lss_c, Pss, pade_ss)
        figc.update(pole_summary(closed_loop_eigs(Lss_c), discrete=False))

        # closed-loop poles, discrete (matched C, ZOH plant, z^-1)
        Lss_d = None
        for n in names:
            bm, am = disc[n][0], disc[n][1]
            sec = control.ss(control.tf(bm, am, T))
            Lss_d = sec if Lss_d is None else control.series(Lss_d, sec)
        Lss_d = control.series(Lss_d, Pzoh_ss, delay_ss)
        figd.update(pole_summary(closed_loop_eigs(Lss_d), discrete=True))

        Lc_fr[lname] = Cc_fun(names, fr) * plant_cont(jw(fr), "literal", True)
        Ld_fr[lname] = Cd_fun(names, fr) * hz / zw(fr)
        # state-space loop vs frequency-response loop
        hL = np.array([complex(Lss_d(z)) for z in zw(fr)])
        check(np.max(np.abs(hL / Ld_fr[lname] - 1.0)) < 1e-6, "discrete loop ss mismatch %s" % lname)
        figc["response"] = resp(Lc_fr[lname])
        figd["response"] = resp(Ld_fr[lname])
        loops[lname] = {"blocks": list(names), "continuous": figc, "discrete": figd}

    dsc = np.abs((1.0 + Lc_fr["C_m"]) / (1.0 + Lc_fr["C_mp"]))
    dsd = np.abs((1.0 + Ld_fr["C_m"]) / (1.0 + Ld_fr["C_mp"]))
    delta_s = {"C_mp_over_C_m": {
        "definition": "|(1 + C_m P)/(1 + C_mp P)| (linear) at freqs_hz",
        "continuous": [float(v) for v in dsc],
        "discrete": [float(v) for v in dsd],
        "continuous_db": [float(v) for v in 20 * np.log10(dsc)],
        "discrete_db": [float(v) for v in 20 * np.log10(dsd)],
    }}

    params = {
        "fs_hz": FS, "T_s": T,
        "plant": {
            "G_p_um_per_A_s2": G_P,
            "modes": [{"zeta": z, "f_hz": f, "p": p} for z, f, p in MODES],
            "mode_frequency_reading": "literal: w = 2 pi f keeps the sign of f; 'abs' uses |w|",
            "lowpass_hz": LOWPASS_HZ, "delay_s": DELAY_S,
        },
        "pid_design": {"m_tilde_A_s2_per_um": M_TILDE, "gamma": GAMMA,
                       "fc_hz": PID_DESIGNS},
        "pid_printed": PID_PRINTED,
        "notches": NOTCHES,
        "peaks": PEAKS,
        "loops": LOOPS,
        "figures_grid": {"f_min_hz": GRID_F_MIN, "f_max_hz": GRID_F_MAX, "n": GRID_N,
                         "spacing": "log (numpy.geomspace)", "brentq_xtol": BRENT_XTOL},
        "pade_order": PADE_ORDER,
        "definitions": {
            "phase_margin_deg": "180 + angle(L) with angle wrapped to (-180, 180], at the gain "
                                "crossover with the smallest such value (range (0, 360])",
            "phase_margin_signed_deg": "informational: phase_margin_deg wrapped to (-180, 180]",
            "gain_margin_db": "-20 log10 |L| at the phase crossover (Im L = 0, Re L < 0) with "
                              "the smallest |value|",
            "modulus_margin": "min |1 + L| over the grid, refined",
            "s_peak_db": "-20 log10(modulus_margin)",
            "s_unity_hz": "lowest f where |1/(1+L)| = 1",
            "discrete_loop": "L(z) = C_matched(z) P_zoh(z) z^-1",
            "continuous_loop": "L(s) = C(s) P(s), P with exp(-T s); closed-loop poles with Pade(T, 5)",
            "worst_pole": "discrete: max |z|; continuous: max Re s (1/s)",
        },
    }

    ref = {
        "generator": "tools/reference/generate.py",
        "versions": {"numpy": np.__version__, "scipy": scipy.__version__,
                     "control": control.__version__},
        "fs_hz": FS,
        "freqs_hz": FREQS_HZ,
        "params": params,
        "blocks": blocks,
        "plant": plant,
        "loops": loops,
        "delta_s": delta_s,
    }
    with open(os.path.join(FIXTURES, "reference.json"), "w") as fh:
        json.dump(ref, fh, indent=2, allow_nan=False)
        fh.write("\n")

    # ---- Welch ---------------------------------------------------------------
    n = 20000
    t = np.arange(n) / FS
    x = np.random.default_rng(12345).standard_normal(n) * 0.05 + 0.02 * np.sin(TWO_PI * 100.0 * t)
    x = np.ascontiguousarray(x, dtype=np.float64)
    np.save(os.path.join(FIXTURES, "welch_input.npy"), x)
    cases = []
    for window, nperseg, noverlap in (("hann", 2048, 1024), ("hann", 4096, 2048),
                                      ("boxcar", 4096, 2048)):
        f, p = scipy.signal.welch(x, fs=FS, window=window, nperseg=nperseg, noverlap=noverlap,
                                  scaling="density", detrend="constant")
        df = float(f[1] - f[0])
        cases.append({
            "window": window, "nperseg": nperseg, "noverlap": noverlap,
            "scaling": "density", "detrend": "constant", "onesided": True,
            "df_hz": df,
            "f": [float(v) for v in f], "psd": [float(v) for v in p],
            "rms_from_psd": float(math.sqrt(float(np.sum(p)) * df)),
        })
    welch = {
        "generator": "tools/reference/generate.py",
        "versions": ref["versions"],
        "signal": "numpy.random.default_rng(12345).standard_normal(20000) * 0.05 + "
                  "0.02*sin(2 pi 100 t), t = arange(20000)/20000; units um",
        "fs_hz": FS,
        "x": [float(v) for v in x],
        "rms_time_domain_detrended": float(np.std(x - np.mean(x))),
        "cases": cases,
    }
    with open(os.path.join(FIXTURES, "welch_reference.json"), "w") as fh:
        json.dump(welch, fh, indent=2, allow_nan=False)
        fh.write("\n")

    # ---- report ----------------------------------------------------------------
    def fmt(v, spec="%9.3f"):
        return "     None" if v is None else (spec % v)

    print("\nLoop figures (c = continuous, d = discrete matched):")
    print("%-13s %s %9s %9s %9s %9s %9s %9s %9s %6s %11s" % (
        "loop", "k", "fc_Hz", "PM_deg", "GM_dB", "GM_Hz", "MM", "S1_Hz", "Spk_dB", "stable", "worst"))
    for lname, L in loops.items():
        for key in ("continuous", "discrete"):
            d = L[key]
            print("%-13s %s %s %s %s %s %s %s %s %6s %11.6g" % (
                lname, key[0], fmt(d["crossover_hz"]), fmt(d["phase_margin_deg"]),
                fmt(d["gain_margin_db"]), fmt(d["gain_margin_hz"]), fmt(d["modulus_margin"], "%9.4f"),
                fmt(d["s_unity_hz"]), fmt(d["s_peak_db"]), d["stable"], d["worst_pole"]))
    print("\nSensitivity |S| dB at 50/100/150 Hz:")
    for lname in ("C_m", "C_mp"):
        for key in ("continuous", "discrete"):
            s = loops[lname][key]["sensitivity_db"]
            print("  %-5s %-10s %8.2f %8.2f %8.2f" % (lname, key, s["50"], s["100"], s["150"]))
    for key in ("continuous", "discrete"):
        a = loops["C_m"][key]["sensitivity_db"]
        b = loops["C_mp"][key]["sensitivity_db"]
        print("  C_mp - C_m (%s): 100 Hz %.2f dB, 150 Hz %.2f dB" % (
            key, b["100"] - a["100"], b["150"] - a["150"]))
    print("\nSanity (discrete loop): C_m stable=%s, C_m_unstable stable=%s, C_mp stable=%s, "
          "C_mp_rhp stable=%s" % tuple(loops[n]["discrete"]["stable"] for n in
                                        ("C_m", "C_m_unstable", "C_mp", "C_mp_rhp")))
    print("Welch rms: " + ", ".join("%s/%d %.6f" % (c["window"], c["nperseg"], c["rms_from_psd"])
                                    for c in cases) + ", time-domain %.6f" % welch["rms_time_domain_detrended"])
    print("wrote", os.path.join(FIXTURES, "reference.json"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
