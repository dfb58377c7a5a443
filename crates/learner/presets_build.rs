// The build script of herd-learner and herd-py (both `build.rs` include this file): writes
// `$OUT_DIR/presets.rs`, the repository's presets (`configs/*.toml`) compiled in. Plain comments,
// not `//!`: an included file cannot hold inner attributes.

use std::path::PathBuf;

fn main() {
    let configs =
        PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets it")).join("../../configs");
    println!("cargo:rerun-if-changed={}", configs.display());
    let mut entries: Vec<(String, PathBuf)> = std::fs::read_dir(&configs)
        .expect("configs/ beside crates/")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .filter_map(|p| Some((p.file_stem()?.to_str()?.to_string(), p.canonicalize().ok()?)))
        .collect();
    entries.sort();
    let mut out = String::from(
        "/// The presets of `configs/`: `(name, toml text)`, by name.\nconst PRESETS: &[(&str, &str)] = &[\n",
    );
    for (name, path) in &entries {
        println!("cargo:rerun-if-changed={}", path.display());
        out.push_str(&format!("    ({name:?}, include_str!({:?})),\n", path.display().to_string()));
    }
    out.push_str("];\n");
    let dest = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets it")).join("presets.rs");
    std::fs::write(dest, out).expect("writing presets.rs");
}
