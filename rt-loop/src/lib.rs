//! rt-loop: the 20 kHz controller process. A thin shell around
//! [`control::loop_controller::LoopController`]: the RT thread ([`task`])
//! reacts to every sensor sample; the control thread ([`control_thread`])
//! serves mode requests and publishes status; they meet only in wait-free
//! rings ([`handoff`]) and atomics ([`shared`]); the control thread also publishes
//! the timing intervals' histograms ([`histograms`]).

pub mod control_thread;
pub mod handoff;
pub mod histograms;
pub mod shared;
pub mod task;
