//! Properties of discretisation and cascades over random sections: stable
//! resonant pairs, first-order lags and high-passes, and integrating
//! sections (the tamed PID's `s (K_t s + 1)` and a pure `1/s`), each checked
//! against a computation that does not go through the code under test.

use control::discretise::{Method, discretise};
use control::{Biquad, Cascade, Complex64, Section};
use proptest::prelude::*;

const T: f64 = 1.0 / 20_000.0;
const TAU: f64 = std::f64::consts::TAU;

/// A stable biproper section with a resonant pole pair and a zero pair,
/// both below 0.4·f_s.
fn resonant_section() -> impl Strategy<Value = Section> {
    (1.0f64..8_000.0, 0.01f64..2.0, 1.0f64..8_000.0, -1.5f64..1.5).prop_map(|(fp, zp, fz, zz)| {
        let wp = TAU * fp;
        let wz = TAU * fz;
        Section {
            num: [1.0, 2.0 * zz * wz, wz * wz],
            den: [1.0, 2.0 * zp * wp, wp * wp],
        }
    })
}

/// A first-order section `(n1 s + n0) / (s + ω_p)`: a lag (n1 = 0, its zero
/// at infinity), a lead/lag, or a high-pass (n0 = 0, a zero at the origin:
/// the gain is matched at the characteristic frequency, not at DC).
fn first_order_section() -> impl Strategy<Value = Section> {
    (1.0f64..8_000.0, 0usize..3, 1.0f64..8_000.0, 0.1f64..10.0).prop_map(|(fp, kind, fz, k)| {
        let wp = TAU * fp;
        let wz = TAU * fz;
        let num = match kind {
            0 => [0.0, 0.0, k * wp],
            1 => [0.0, k, k * wz],
            _ => [0.0, k, 0.0],
        };
        Section {
            num,
            den: [0.0, 1.0, wp],
        }
    })
}

/// An integrating section: `k (s² + 2ζω s + ω²) / (s (K_t s + 1))` as the
/// tamed PID of eq. (3), or `k (s + ω_z) / s`.
fn integrating_section() -> impl Strategy<Value = Section> {
    (
        1.0f64..8_000.0,
        0.05f64..2.0,
        1e-5f64..1e-3,
        0.1f64..20.0,
        prop::bool::ANY,
    )
        .prop_map(|(fz, zz, kt, k, pid)| {
            let wz = TAU * fz;
            if pid {
                Section {
                    num: [k, 2.0 * k * zz * wz, k * wz * wz],
                    den: [kt, 1.0, 0.0],
                }
            } else {
                Section {
                    num: [0.0, k, k * wz],
                    den: [0.0, 1.0, 0.0],
                }
            }
        })
}

fn any_section() -> impl Strategy<Value = Section> {
    prop_oneof![
        resonant_section(),
        first_order_section(),
        integrating_section()
    ]
}

/// Roots in z of `c0 z² + c1 z + c2` (a biquad's `[b0, b1, b2]` or
/// `[1, a1, a2]`), by the quadratic formula here rather than the crate's.
fn z_roots(c: [f64; 3]) -> Vec<Complex64> {
    let (a, b, cc) = (
        Complex64::from(c[0]),
        Complex64::from(c[1]),
        Complex64::from(c[2]),
    );
    let d = (b * b - 4.0 * a * cc).sqrt();
    // the larger root without cancellation, the other from the product
    let q = if (b.conj() * d).re >= 0.0 {
        -0.5 * (b + d)
    } else {
        -0.5 * (b - d)
    };
    if q.norm() == 0.0 {
        return vec![Complex64::from(0.0); 2];
    }
    vec![q / a, cc / q]
}

/// The largest distance between two root sets of two, paired the better way.
fn root_distance(got: &[Complex64], want: &[Complex64]) -> f64 {
    assert_eq!(got.len(), 2);
    assert_eq!(want.len(), 2);
    let straight = (got[0] - want[0]).norm().max((got[1] - want[1]).norm());
    let crossed = (got[0] - want[1]).norm().max((got[1] - want[0]).norm());
    straight.min(crossed)
}

/// Finite roots in s of `[s², s¹, s⁰]`.
fn s_roots(p: [f64; 3]) -> Vec<Complex64> {
    if p[0] != 0.0 {
        z_roots(p)
    } else if p[1] != 0.0 {
        vec![Complex64::from(-p[2] / p[1])]
    } else {
        Vec::new()
    }
}

/// `Π (coefficients in z⁻¹)`, multiplied out: `[1, c1, c2, ...]`.
fn multiply_out(polys: impl Iterator<Item = [f64; 3]>) -> Vec<f64> {
    polys.fold(vec![1.0], |acc, p| {
        let mut out = vec![0.0; acc.len() + 2];
        for (i, a) in acc.iter().enumerate() {
            for (j, b) in p.iter().enumerate() {
                out[i + j] += a * b;
            }
        }
        out
    })
}

/// `Σ c_k w^k`, and `Σ |c_k| |w|^k` (its rounding scale).
fn eval_in(c: &[f64], w: Complex64) -> (Complex64, f64) {
    let mut value = Complex64::from(0.0);
    let mut scale = 0.0;
    let mut power = Complex64::from(1.0);
    for &ck in c {
        value += ck * power;
        scale += ck.abs() * power.norm();
        power *= w;
    }
    (value, scale)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn matching_maps_every_pole_and_zero_by_e_to_the_st_and_matches_the_gain(
        section in any_section()
    ) {
        let q = discretise(&section, T, Method::PoleZeroMatching).unwrap();
        let order = if section.den[0] != 0.0 { 2 } else { 1 };
        // poles: e^{sT} of each continuous pole, padded with z = 0 to two
        let mut want_poles: Vec<Complex64> =
            s_roots(section.den).iter().map(|s| (s * T).exp()).collect();
        prop_assert_eq!(want_poles.len(), order, "{:?}", section);
        want_poles.resize(2, Complex64::from(0.0));
        let got_poles = z_roots([1.0, q.a[0], q.a[1]]);
        prop_assert!(
            root_distance(&got_poles, &want_poles) < 1e-7,
            "poles {:?} against {:?} of {:?}", got_poles, want_poles, section
        );
        // zeros: e^{sT} of each finite zero, the zeros at infinity at
        // z = −1 (matched Z), padded with z = 0 to two
        let mut want_zeros: Vec<Complex64> =
            s_roots(section.num).iter().map(|s| (s * T).exp()).collect();
        prop_assert!(want_zeros.len() <= order);
        want_zeros.resize(order, Complex64::from(-1.0));
        want_zeros.resize(2, Complex64::from(0.0));
        prop_assert!(q.b[0] != 0.0, "{:?}", q);
        let got_zeros = z_roots(q.b);
        prop_assert!(
            root_distance(&got_zeros, &want_zeros) < 1e-7,
            "zeros {:?} against {:?} of {:?}", got_zeros, want_zeros, section
        );
        for p in &got_poles {
            prop_assert!(p.norm() < 1.0 || (section.den[2] == 0.0 && (p - 1.0).norm() < 1e-12),
                "pole {} of {:?}", p, section);
        }
        // the gain, from the coefficients directly
        let b1 = q.b[0] + q.b[1] + q.b[2];
        if section.den[2] == 0.0 {
            // one pole at z = 1: (1 − z⁻¹)(1 − p₂ z⁻¹) has p₂ = a2, and the
            // residue lim (z−1)/T·H(z) = b(1) / (T (1 − a2)) is the
            // continuous lim s·H(s) = n0 / d1
            prop_assert!((1.0 + q.a[0] + q.a[1]).abs() < 1e-12, "{:?}", q);
            prop_assert!(q.integrates());
            let residue = b1 / (T * (1.0 - q.a[1]));
            let want = section.num[2] / section.den[1];
            prop_assert!((residue - want).abs() <= 1e-9 * want.abs(),
                "residue {} against {} of {:?}", residue, want, section);
        } else if section.num[2] != 0.0 {
            let dc = section.num[2] / section.den[2];
            let got = b1 / (1.0 + q.a[0] + q.a[1]);
            prop_assert!((got - dc).abs() <= 1e-9 * dc.abs(), "dc {} against {}", got, dc);
        } else {
            // a zero at the origin: the magnitude matches at ω_p
            let w = section.den[2] / section.den[1];
            let zinv = Complex64::from_polar(1.0, -w * T);
            let got = (q.b[0] + zinv * (q.b[1] + zinv * q.b[2]))
                / (1.0 + zinv * (q.a[0] + zinv * q.a[1]));
            let s = Complex64::new(0.0, w);
            let want = (section.num[1] * s + section.num[2]) / (s + section.den[2]);
            prop_assert!((got.norm() - want.norm()).abs() <= 1e-9 * want.norm(),
                "|H| {} against {} at {} rad/s", got.norm(), want.norm(), w);
        }
    }

    #[test]
    fn tustin_is_exact_at_the_prewarp_frequency_and_keeps_dc_and_stability(
        section in any_section()
    ) {
        let q = discretise(&section, T, Method::TustinPrewarp).unwrap();
        let zresp = |w: f64| {
            let zinv = Complex64::from_polar(1.0, -w * T);
            (q.b[0] + zinv * (q.b[1] + zinv * q.b[2])) / (1.0 + zinv * (q.a[0] + zinv * q.a[1]))
        };
        // s = c (1 − z⁻¹)/(1 + z⁻¹) with c = ω₀ / tan(ω₀T/2) is s = jω₀ at
        // z = e^{jω₀T}: the discrete response there is the continuous one,
        // complex, not only in magnitude
        if let Some(w0) = section.characteristic_frequency()
            && w0 * T / 2.0 < std::f64::consts::FRAC_PI_2 * 0.999
        {
            let s = Complex64::new(0.0, w0);
            let eval = |p: [f64; 3]| (p[0] * s + p[1]) * s + p[2];
            let want = eval(section.num) / eval(section.den);
            // rounding scale: the numerator's terms over the denominator
            let terms = section.num[0] * w0 * w0 + section.num[1].abs() * w0 + section.num[2].abs();
            let scale = want.norm().max(terms / eval(section.den).norm());
            let got = zresp(w0);
            prop_assert!((got - want).norm() <= 1e-9 * scale,
                "H(e^jw0T) {} against H(jw0) {} at w0 {} of {:?}", got, want, w0, section);
        }
        let poles = z_roots([1.0, q.a[0], q.a[1]]);
        if section.den[2] == 0.0 {
            // the integrator maps to z = 1 exactly, the other pole inside
            prop_assert!(q.integrates(), "{:?}", q);
            let (near, other) = if (poles[0] - 1.0).norm() < (poles[1] - 1.0).norm() {
                (poles[0], poles[1])
            } else {
                (poles[1], poles[0])
            };
            prop_assert!((near - 1.0).norm() < 1e-9, "{:?}", poles);
            prop_assert!(other.norm() < 1.0, "{:?}", poles);
        } else {
            let dc = section.num[2] / section.den[2];
            prop_assert!((q.dc_gain() - dc).abs() <= 1e-7 * dc.abs().max(1e-12));
            prop_assert!(poles.iter().all(|p| p.norm() < 1.0), "{:?}", poles);
        }
    }

    #[test]
    fn cascade_response_is_the_multiplied_out_transfer_function(
        sections in proptest::collection::vec(resonant_section(), 1..6),
        f in 0.1f64..9_999.0,
    ) {
        let biquads: Vec<Biquad> = sections
            .iter()
            .map(|s| discretise(s, T, Method::PoleZeroMatching).unwrap())
            .collect();
        // N(z⁻¹) / D(z⁻¹) with the polynomials multiplied out and evaluated
        // term by term
        let num = multiply_out(biquads.iter().map(|q| q.b));
        let den = multiply_out(biquads.iter().map(|q| [1.0, q.a[0], q.a[1]]));
        let zinv = Complex64::from_polar(1.0, -TAU * f * T);
        let (n, n_scale) = eval_in(&num, zinv);
        let (d, d_scale) = eval_in(&den, zinv);
        let want = n / d;
        let got = Cascade::new(biquads).unwrap().response(f, T);
        // forward error of a sum of k terms: k·ε·Σ|terms|, relative to N and D
        let k = num.len() as f64;
        let tol = 4.0 * k * f64::EPSILON * (n_scale / n.norm() + d_scale / d.norm()) + 1e-12;
        prop_assert!((got - want).norm() <= tol * want.norm(),
            "{} against {} (tolerance {:e})", got, want, tol);
    }

    #[test]
    fn cascade_step_is_the_multiplied_out_difference_equation(
        sections in proptest::collection::vec(resonant_section(), 1..6),
        input in proptest::collection::vec(-1.0f64..1.0, 1..64),
    ) {
        let biquads: Vec<Biquad> = sections
            .iter()
            .map(|s| discretise(s, T, Method::PoleZeroMatching).unwrap())
            .collect();
        let b = multiply_out(biquads.iter().map(|q| q.b));
        let a = multiply_out(biquads.iter().map(|q| [1.0, q.a[0], q.a[1]]));
        let cascade = Cascade::new(biquads).unwrap();
        let mut state = cascade.new_state();
        // y[k] = Σ b_i x[k−i] − Σ_{i≥1} a_i y[k−i], direct form I, and the
        // rounding scale of each output: Σ |b_i x[k−i]| + Σ |a_i y[k−i]|
        let mut ys: Vec<f64> = Vec::new();
        for (k, &x) in input.iter().enumerate() {
            let mut want = 0.0;
            let mut scale = 0.0;
            for (i, bi) in b.iter().enumerate().take(k + 1) {
                want += bi * input[k - i];
                scale += (bi * input[k - i]).abs();
            }
            for (i, ai) in a.iter().enumerate().skip(1).take(k) {
                want -= ai * ys[k - i];
                scale += (ai * ys[k - i]).abs();
            }
            let got = cascade.step(&mut state, x);
            // Rounding grows with the steps taken (the recursion feeds it back),
            // and the multiplied-out reference of up to 10 lightly damped poles
            // near z = 1 is itself ill-conditioned (a 2.8e-8 difference at
            // sample 20 on a scale of 1.2e3 was seen): 1e-10·(k+1)² of the
            // scale. A wrong coefficient or sign differs by the scale itself.
            let tol = 1e-10 * (k as f64 + 1.0).powi(2) * scale.max(1e-300);
            prop_assert!((got - want).abs() <= tol,
                "sample {}: {} against {} (scale {:e})", k, got, want, scale);
            ys.push(want);
        }
    }
}
