//! Comparing computed numbers with reference values (the scipy / python-control fixtures).

use std::path::PathBuf;

use serde_json::Value;

/// `name` in the reference fixtures, `control/tests/fixtures/` (where
/// `tools/reference/generate.py` writes them; the crates that test against them, `control`,
/// `spectra` and `analyzer`, all read them there).
pub fn fixture(name: &str) -> PathBuf {
    crate::workspace().join("control/tests/fixtures").join(name)
}

/// The JSON fixture `name` (see [`fixture`]), parsed; panics naming the file.
pub fn fixture_json(name: &str) -> Value {
    let path = fixture(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// A JSON array of numbers as `f64`s; panics on anything else.
pub fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap_or_else(|| panic!("not an array: {v}"))
        .iter()
        .map(|x| x.as_f64().unwrap_or_else(|| panic!("not a number: {x}")))
        .collect()
}

/// Largest relative error; a bin whose reference value is below `1e-12` of
/// the largest reference value is compared absolutely against that floor instead
/// (the DC bin of a boxcar segment after mean removal is zero up to
/// rounding: scipy has 1.4e-37 there). Panics if the lengths differ.
pub fn max_rel_error(got: &[f64], want: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len());
    let floor = 1e-12 * want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    got.iter()
        .zip(want)
        .map(|(g, w)| (g - w).abs() / w.abs().max(floor))
        .fold(0.0, f64::max)
}
