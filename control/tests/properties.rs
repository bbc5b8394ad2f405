//! Properties of discretisation and cascades over random stable sections.

use control::discretise::{Method, discretise};
use control::{Biquad, Cascade, Section};
use proptest::prelude::*;

const T: f64 = 1.0 / 20_000.0;

/// A stable biproper section with a resonant pole pair and a zero pair,
/// both below 0.4·f_s.
fn stable_section() -> impl Strategy<Value = Section> {
    (1.0f64..8_000.0, 0.01f64..2.0, 1.0f64..8_000.0, -1.5f64..1.5).prop_map(|(fp, zp, fz, zz)| {
        let wp = std::f64::consts::TAU * fp;
        let wz = std::f64::consts::TAU * fz;
        Section {
            num: [1.0, 2.0 * zz * wz, wz * wz],
            den: [1.0, 2.0 * zp * wp, wp * wp],
        }
    })
}

proptest! {
    #[test]
    fn matching_preserves_dc_gain_and_maps_stable_poles_inside(section in stable_section()) {
        let q = discretise(&section, T, Method::PoleZeroMatching).unwrap();
        let dc = section.num[2] / section.den[2];
        prop_assert!((q.dc_gain() - dc).abs() <= 1e-9 * dc.abs());
        for p in q.poles() {
            prop_assert!(p.norm() < 1.0, "pole {} of {:?}", p, section);
        }
        // Each continuous pole maps to e^{sT}.
        let mut want: Vec<f64> = section.poles().iter().map(|s| (s * T).exp().norm()).collect();
        let mut got: Vec<f64> = q.poles().iter().map(|p| p.norm()).collect();
        want.sort_by(f64::total_cmp);
        got.sort_by(f64::total_cmp);
        for (g, w) in got.iter().zip(&want) {
            prop_assert!((g - w).abs() < 1e-9);
        }
    }

    #[test]
    fn tustin_preserves_dc_gain_and_stability(section in stable_section()) {
        let q = discretise(&section, T, Method::TustinPrewarp).unwrap();
        let dc = section.num[2] / section.den[2];
        prop_assert!((q.dc_gain() - dc).abs() <= 1e-7 * dc.abs().max(1e-12));
        prop_assert!(q.poles().iter().all(|p| p.norm() < 1.0));
    }

    #[test]
    fn cascade_response_is_the_product_of_its_sections(
        sections in proptest::collection::vec(stable_section(), 1..6),
        f in 0.1f64..9_999.0,
    ) {
        let biquads: Vec<Biquad> = sections
            .iter()
            .map(|s| discretise(s, T, Method::PoleZeroMatching).unwrap())
            .collect();
        let product: control::Complex64 = biquads.iter().map(|q| q.response(f, T)).product();
        let cascade = Cascade::new(biquads);
        let got = cascade.response(f, T);
        prop_assert!((got - product).norm() <= 1e-12 * product.norm().max(1e-300));
    }

    #[test]
    fn cascade_step_equals_sections_stepped_in_turn(
        sections in proptest::collection::vec(stable_section(), 1..6),
        input in proptest::collection::vec(-1.0f64..1.0, 1..64),
    ) {
        let biquads: Vec<Biquad> = sections
            .iter()
            .map(|s| discretise(s, T, Method::PoleZeroMatching).unwrap())
            .collect();
        let cascade = Cascade::new(biquads.clone());
        let mut state = cascade.new_state();
        let mut states = vec![control::BiquadState::default(); biquads.len()];
        for &x in &input {
            let mut y = x;
            for (q, s) in biquads.iter().zip(states.iter_mut()) {
                y = q.step(s, y);
            }
            prop_assert_eq!(cascade.step(&mut state, x).to_bits(), y.to_bits());
        }
    }
}
