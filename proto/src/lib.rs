//! The fairgne gRPC protocol (`fairgne.v1`), generated at build time from
//! `proto/fairgne/v1/*.proto` by `protox` + `tonic-prost-build` (no `protoc` needed).

#[allow(clippy::all, missing_docs)]
pub mod v1 {
    tonic::include_proto!("fairgne.v1");

    /// The encoded `FileDescriptorSet` of `fairgne.v1` (with its imports), for server
    /// reflection so stock clients (grpcurl, grpcio) need no `.proto` files.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/fairgne_v1_descriptor.bin"));
}

pub mod auth;
pub mod client;
pub mod listener;
