//! The set-up every fairgne binary shares, so that it is done one way: logging and the
//! `/metrics` endpoint here (and `scrape`, reading a page back), the
//! shutdown signal in `fairgne_core::shutdown` (the library crates observe it too), the
//! coordinator client in `fairgne_proto::client`.

pub mod log;
#[cfg(feature = "metrics")]
pub mod metrics;
pub mod scrape;
