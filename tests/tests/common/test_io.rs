//! The test as the I/O process of one rt-loop: testkit's [`IoPeer`] under a
//! name of this crate, so that a test file can give it the samples it sends
//! as methods of its own (`impl TestIo { ... }`: in lockstep in
//! `bus_input.rs`, in real time in `bus_times.rs`).
//! (Included by path, `#[path = "common/test_io.rs"] mod test_io;`, by the
//! test files that use it.)

use testkit::io_peer::IoPeer;

/// An [`IoPeer`] that a test file adds its own methods to.
pub struct TestIo(pub IoPeer);

impl std::ops::Deref for TestIo {
    type Target = IoPeer;
    fn deref(&self) -> &IoPeer {
        &self.0
    }
}

impl std::ops::DerefMut for TestIo {
    fn deref_mut(&mut self) -> &mut IoPeer {
        &mut self.0
    }
}
