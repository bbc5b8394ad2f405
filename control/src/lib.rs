//! Pure control mathematics for nanotrack, the paper's controller and plant:
//! continuous blocks built from factored sections, discretisation (pole-zero
//! matching and pre-warped Tustin), biquad cascades with separate state,
//! state-space realisations (exact ZOH), loop analysis and the peak-filter
//! design method of Sec. IV.
//!
//! Architecture invariant: no I/O, no threads, no iceoryx2, no `unsafe`.
//! The hot path ([`Cascade::step`]) neither allocates nor returns `Result`.
#![forbid(unsafe_code)]

pub mod analysis;
pub mod auto_peaks;
pub mod autotune;
pub mod biquad;
pub mod blocks;
pub mod build;
pub mod config;
pub mod controller;
pub mod discretise;
pub mod disturbance;
pub mod excitation;
pub mod loop_controller;
pub mod peak_design;
pub mod plant;
pub mod plant_sim;
pub mod section;
pub mod simulation;
pub mod state_space;
pub mod tracking;

pub use biquad::{
    Biquad, BiquadState, Cascade, CascadeFilter, CascadeState, MAX_SECTIONS, TooManySections,
};
pub use blocks::{PeakZeros, PidGains};
pub use config::{ConfigError, Settings};
pub use controller::{Block, ControllerDesign, DiscreteController};
pub use discretise::Method;
pub use num_complex::Complex64;
pub use plant::Plant;
pub use section::Section;
pub use state_space::StateSpace;
