//! The code tonic-prost-build generates from `proto/cpl.proto` (package
//! `cpl.v1`), and the encoded file descriptor set the reflection service
//! serves. Only [`super::convert`] and the service and client files should
//! need these types; everything else speaks the domain types.

#![allow(clippy::all, clippy::pedantic, missing_docs)]

tonic::include_proto!("cpl.v1");

/// `proto/cpl.proto` compiled, with its comments (for server reflection).
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("cpl_descriptor");
