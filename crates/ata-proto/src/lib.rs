//! The `ata.v1` protocol: generated gRPC code, its file descriptor set, and the one place its
//! messages convert to and from the domain types (both directions, for the middleware and the
//! backends alike).

pub mod codec;
pub mod convert;

pub use convert::DecodeLimits;

/// The `ata.v1` package: the controller-facing `AtaService`, the backend-facing
/// `PolicyBackend` and their messages.
#[allow(missing_docs, clippy::all)]
pub mod v1 {
    tonic::include_proto!("ata.v1");
}

/// The encoded `FileDescriptorSet` of all `ata.v1` files (for gRPC reflection).
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/ata_descriptor.bin"));

/// Fully qualified name of the controller-facing service.
pub const ATA_SERVICE: &str = "ata.v1.AtaService";
/// Fully qualified name of the backend-facing service.
pub const POLICY_BACKEND_SERVICE: &str = "ata.v1.PolicyBackend";
