//! Controller designs (continuous, named blocks) and their discrete
//! realisations (a biquad cascade).

use crate::biquad::Cascade;
use crate::discretise::{DiscretiseError, Method, discretise};
use crate::section::Section;
use num_complex::Complex64;

/// One named block of a controller (`pid`, `notch1`, `peak2`, ...).
#[derive(Clone, Debug, PartialEq)]
pub struct Block {
    /// Name used in reports and JSON.
    pub name: String,
    /// The continuous transfer function.
    pub section: Section,
}

/// A continuous controller: blocks in cascade order, e.g.
/// C_mp = C_pid · N₁ · N₂ · C_pf,1 · C_pf,2 (eq. (15)).
#[derive(Clone, Debug, PartialEq)]
pub struct ControllerDesign {
    /// `C_30`, `C_60`, `C_m`, `C_mp`, ...
    pub name: String,
    /// Blocks in signal order.
    pub blocks: Vec<Block>,
}

/// A block that failed to discretise, and why.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{} block `{}` cannot be discretised: {}", .controller, .block, .error)]
pub struct BlockError {
    /// Controller name.
    pub controller: String,
    /// Block name.
    pub block: String,
    /// The reason.
    pub error: DiscretiseError,
}

impl ControllerDesign {
    /// C(jω) at `f_hz`.
    pub fn response(&self, f_hz: f64) -> Complex64 {
        self.blocks
            .iter()
            .map(|b| b.section.response(f_hz))
            .product()
    }

    /// This design followed by more blocks (e.g. C_m plus peak filters).
    pub fn with_blocks(&self, name: &str, extra: impl IntoIterator<Item = Block>) -> Self {
        let mut blocks = self.blocks.clone();
        blocks.extend(extra);
        Self {
            name: name.to_owned(),
            blocks,
        }
    }

    /// The continuous sections in order.
    pub fn sections(&self) -> Vec<Section> {
        self.blocks.iter().map(|b| b.section).collect()
    }

    /// Discretises each block (allocates; build time only).
    pub fn discretise(
        &self,
        sample_period_s: f64,
        method: Method,
    ) -> Result<DiscreteController, BlockError> {
        let sections = self
            .blocks
            .iter()
            .map(|b| {
                discretise(&b.section, sample_period_s, method).map_err(|error| BlockError {
                    controller: self.name.clone(),
                    block: b.name.clone(),
                    error,
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let cascade = Cascade::new(sections).map_err(|_| BlockError {
            controller: self.name.clone(),
            block: self.blocks[crate::MAX_SECTIONS].name.clone(),
            error: DiscretiseError::BeyondMaxSections,
        })?;
        Ok(DiscreteController {
            name: self.name.clone(),
            block_names: self.blocks.iter().map(|b| b.name.clone()).collect(),
            cascade,
            sample_period_s,
            method,
        })
    }
}

/// A controller ready to run: the discrete cascade and its provenance.
#[derive(Clone, Debug, PartialEq)]
pub struct DiscreteController {
    /// Controller name.
    pub name: String,
    /// Block names, one per cascade section.
    pub block_names: Vec<String>,
    /// The biquads.
    pub cascade: Cascade,
    /// T = 1/f_s.
    pub sample_period_s: f64,
    /// How it was discretised.
    pub method: Method,
}

impl DiscreteController {
    /// C(e^{jωT}) at `f_hz`.
    pub fn response(&self, f_hz: f64) -> Complex64 {
        self.cascade.response(f_hz, self.sample_period_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::blocks::notch;

    fn notches(n: usize) -> ControllerDesign {
        ControllerDesign {
            name: "C_many".into(),
            blocks: (0..n)
                .map(|i| Block {
                    name: format!("notch{}", i + 1),
                    section: notch(1000.0 + 100.0 * i as f64, 0.2, 0.05),
                })
                .collect(),
        }
    }

    #[test]
    fn a_controller_beyond_the_most_sections_is_refused_naming_the_first_block_too_many() {
        let t = 1.0 / 20_000.0;
        let fits = notches(crate::MAX_SECTIONS)
            .discretise(t, Method::PoleZeroMatching)
            .unwrap();
        assert_eq!(fits.cascade.sections().len(), crate::MAX_SECTIONS);
        let err = notches(crate::MAX_SECTIONS + 1)
            .discretise(t, Method::PoleZeroMatching)
            .unwrap_err();
        assert_eq!(err.error, DiscretiseError::BeyondMaxSections);
        assert_eq!(err.block, format!("notch{}", crate::MAX_SECTIONS + 1));
        assert!(err.to_string().contains("(16)"), "{err}");
    }
}
