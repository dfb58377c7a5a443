//! Compiles herd's wire protocol (`proto/herd/v1/herd.proto`) with a vendored `protoc`, so a
//! build needs nothing installed beyond the Rust toolchain.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    // SAFETY: build scripts are single-threaded; nothing else reads the environment now.
    unsafe { std::env::set_var("PROTOC", protoc) };
    tonic_prost_build::configure().compile_protos(&["../../proto/herd/v1/herd.proto"], &["../../proto"])?;
    println!("cargo:rerun-if-changed=../../proto/herd/v1/herd.proto");
    Ok(())
}
