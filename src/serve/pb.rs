//! The generated `cknet.v1` messages, client and server, and the descriptor set for reflection.
#![allow(clippy::all, missing_docs)]

tonic::include_proto!("cknet.v1");

/// Encoded `FileDescriptorSet` of `cknet.v1`, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("cknet_descriptor");
