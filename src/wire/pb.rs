//! The generated `cknet.v1` messages, client and server, and the descriptor set for reflection.
#![allow(clippy::all, missing_docs)]

tonic::include_proto!("cknet.v1");

/// KServe's Open Inference Protocol v2 (`inference.GRPCInferenceService`).
pub mod oip {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("inference");
}

/// Encoded `FileDescriptorSet` of `cknet.v1` and `inference`, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("cknet_descriptor");
