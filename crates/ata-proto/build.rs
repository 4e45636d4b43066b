//! Compiles `proto/ata/v1/*.proto` with protox (pure Rust, no protoc) and tonic-prost-build.

use std::path::PathBuf;

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?).join("../../proto");
    let files = ["ata/v1/types.proto", "ata/v1/backend.proto", "ata/v1/ata.proto"];
    for f in &files {
        println!("cargo:rerun-if-changed={}", root.join(f).display());
    }
    let fds = protox::compile(files, [&root])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("ata_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        // Image bytes are carried as `bytes::Bytes`, so frames are not copied on decode.
        .bytes(".ata.v1.Image.data")
        // Bounds repeated fields on the wire before prost decodes them (src/codec.rs).
        .codec_path("crate::codec::BoundedCodec")
        .compile_fds(fds)?;
    Ok(())
}
