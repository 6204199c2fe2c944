//! The iceoryx2 transition message as protobuf (`fairgne.bench.v1`), for
//! `actor/benches/transport.rs` to compare a protobuf gRPC stream with shared memory on the
//! same content. Only that benchmark depends on it; production streams use `fairgne.v1`'s
//! `LearnerStream` (`fairgne-proto`).

#[allow(clippy::all, missing_docs)]
pub mod v1 {
    tonic::include_proto!("fairgne.bench.v1");
}
