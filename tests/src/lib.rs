//! The process-level tests of nanotrack (`tests/`): they spawn the real release binaries
//! (built by `./test.sh` first). Their helpers are in `testkit`.
