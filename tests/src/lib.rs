//! Helpers for integration tests that spawn the real binaries (to be written).
