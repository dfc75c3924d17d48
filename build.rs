//! Compiles `proto/cknet/v1/cknet.proto` and `proto/inference/oip_v2.proto` (KServe's Open Inference
//! Protocol v2) with protox (pure Rust, no system `protoc`) and generates the
//! tonic client and server, plus the encoded descriptor set that server reflection serves.

use prost::Message;
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto");
    let fds = protox::compile(
        ["cknet/v1/cknet.proto", "inference/oip_v2.proto"],
        ["proto"],
    )?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("cknet_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure()
        .bytes(".cknet.v1")
        .bytes(".inference")
        .compile_fds(fds)?;
    Ok(())
}
