//! `rth-proto`: the wire contract, generated from `rth/v1/policy.proto` at build
//! time (pure Rust, via protox). No logic lives here.

pub mod v1 {
    tonic::include_proto!("rth.v1");

    /// The encoded file descriptor set, for gRPC server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/rth_descriptor.bin"));
}
