//! The Python tests' setup: a Python venv with the pinned packages of
//! `python/requirements.txt` (`HERD_PYTHON_VENV`, or one made under `target/python-venv`), and
//! in the workspace's own target directory and profile (`dev`, whose settings are the test
//! profile's), so that both are built on the test build's compiled Candle and tonic, either a
//! `herd` built with `--features python` (the Gymnasium bridge's tests; copied to
//! `target/python-bridge/herd`) or the `herd` Python package's wheel, built by maturin and
//! installed into the venv (the package's tests). Both are no-ops when up to date. (`cargo
//! test` does not hold the target directory's lock while tests run, so these nested builds do
//! not wait on it.)
//!
//! Without a CPython whose shared libpython exists, the tests print `SKIPPED:` and the reason
//! — unless `HERD_REQUIRE_PYTHON=1` (as `.ci/run` sets where it finds one), where that is a
//! failure. Any other failure (the build, pip) always fails the test.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// What the bridge tests run: the Python-enabled `herd` and the venv.
#[derive(Debug, Clone)]
pub(crate) struct Bridge {
    pub herd: PathBuf,
    pub venv: PathBuf,
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().unwrap()
}

/// The interpreter the bridge links: `PYO3_PYTHON`, else Debian's `/usr/bin/python3`, else
/// `python3`, if it has a shared libpython; `Err(why)` otherwise.
fn python() -> Result<String, String> {
    let candidates: Vec<String> = std::env::var("PYO3_PYTHON")
        .into_iter()
        .chain(["/usr/bin/python3".to_string(), "python3".to_string()])
        .collect();
    for py in &candidates {
        let probe = Command::new(py)
            .args([
                "-c",
                "import sysconfig, os; d = sysconfig.get_config_var('LIBDIR') or ''; \
                 l = sysconfig.get_config_var('LDLIBRARY') or ''; \
                 print(int(bool(sysconfig.get_config_var('Py_ENABLE_SHARED')) and os.path.exists(os.path.join(d, l))))",
            ])
            .output();
        if let Ok(out) = probe
            && out.status.success()
            && String::from_utf8_lossy(&out.stdout).trim() == "1"
        {
            return Ok(py.clone());
        }
    }
    Err(format!("no CPython with a shared libpython among {candidates:?}"))
}

/// A cargo command with the environment the shell gave this test run, less what cargo set
/// for the test itself (`CARGO_PKG_*`, `CARGO_MANIFEST_DIR`, …): build scripts that watch
/// such variables would otherwise rebuild their crates on every nested run.
pub(crate) fn cargo() -> Command {
    without_cargo_env(Command::new(env!("CARGO")))
}

/// `c` without the `CARGO_*` variables cargo set for this test (see [`cargo`]); for a
/// command that runs cargo itself (maturin).
pub(crate) fn without_cargo_env(mut c: Command) -> Command {
    for (key, _) in std::env::vars_os() {
        if let Some(k) = key.to_str()
            && k.starts_with("CARGO_")
            && !matches!(k, "CARGO_HOME" | "CARGO_NET_OFFLINE")
        {
            c.env_remove(k);
        }
    }
    c
}

/// The workspace's target directory.
fn target_dir() -> PathBuf {
    let root = repo();
    let target = std::env::var("CARGO_TARGET_DIR").map(PathBuf::from).unwrap_or_else(|_| root.join("target"));
    if target.is_absolute() { target } else { root.join(target) }
}

/// Where the bridge's `herd` is copied and the package's wheel is written.
fn python_target() -> PathBuf {
    target_dir().join("python-bridge")
}

fn setup() -> Result<Bridge, String> {
    let py = python()?;
    let root = repo();
    let out = python_target();
    std::fs::create_dir_all(&out).unwrap();
    // The build puts the Python-enabled `herd` where the test build's `herd` is
    // (target/debug/herd, which the other test binaries run): keep that one aside and put it
    // back afterwards (renames: cargo's own copy in target/debug/deps is not touched).
    let uplifted = target_dir().join("debug/herd");
    let kept = out.join("herd-without-python");
    let _ = std::fs::remove_file(&kept);
    let had = std::fs::hard_link(&uplifted, &kept).is_ok();
    let status = cargo()
        .current_dir(&root)
        .env("PYO3_PYTHON", &py)
        .args(["build", "--locked", "-p", "herd-cli", "--features", "python", "--target-dir"])
        .arg(target_dir())
        .status()
        .expect("running cargo");
    let herd = out.join("herd");
    let copied = status.success() && std::fs::copy(&uplifted, &herd).is_ok();
    if had {
        std::fs::rename(&kept, &uplifted).unwrap();
    }
    assert!(status.success(), "building herd with --features python failed ({status})");
    assert!(copied, "copying {} to {}", uplifted.display(), herd.display());
    Ok(Bridge { herd, venv: venv(&py) })
}

/// `HERD_PYTHON_VENV`, or a venv of `python/requirements.txt` made (once per change of that
/// file) under the target directory.
fn venv(py: &str) -> PathBuf {
    let root = repo();
    let target = target_dir();
    match std::env::var_os("HERD_PYTHON_VENV") {
        Some(v) => PathBuf::from(v),
        None => {
            let v = target.join("python-venv");
            let stamp = v.join("requirements.txt");
            let want = std::fs::read_to_string(root.join("python/requirements.txt")).unwrap();
            if std::fs::read_to_string(&stamp).ok().as_deref() != Some(want.as_str()) {
                let ok = Command::new(&py).args(["-m", "venv"]).arg(&v).status().map(|s| s.success());
                assert!(matches!(ok, Ok(true)), "{py} -m venv {} failed", v.display());
                let ok = Command::new(v.join("bin/pip"))
                    .args(["install", "--quiet", "-r"])
                    .arg(root.join("python/requirements.txt"))
                    .status()
                    .map(|s| s.success());
                assert!(matches!(ok, Ok(true)), "pip install -r python/requirements.txt failed");
                std::fs::write(&stamp, want).unwrap();
            }
            v
        }
    }
}

/// The `herd` Python package's wheel, built by maturin (from the venv; the `dev` profile, in the
/// workspace's target directory) and installed into the venv; returns the venv. `Err(why)` where no CPython is
/// found (the caller decides whether that skips or fails).
fn setup_package() -> Result<PathBuf, String> {
    let py = python()?;
    let root = repo();
    let venv = venv(&py);
    let wheels = python_target().join("wheels");
    let _ = std::fs::remove_dir_all(&wheels);
    let status = without_cargo_env(Command::new(venv.join("bin/maturin")))
        .current_dir(&root)
        .env("CARGO", env!("CARGO"))
        .env("CARGO_TARGET_DIR", target_dir())
        .args(["build", "--locked", "--profile", "dev", "-m", "crates/py/Cargo.toml", "--interpreter"])
        .arg(venv.join("bin/python"))
        .arg("--out")
        .arg(&wheels)
        .status()
        .expect("running maturin");
    assert!(status.success(), "maturin build of crates/py failed ({status})");
    let wheel = std::fs::read_dir(&wheels)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.extension().is_some_and(|x| x == "whl"))
        .expect("maturin wrote a wheel");
    let status = Command::new(venv.join("bin/pip"))
        .args(["install", "--quiet", "--force-reinstall", "--no-deps"])
        .arg(&wheel)
        .status()
        .expect("running pip");
    assert!(status.success(), "pip install {} failed", wheel.display());
    Ok(venv)
}

/// The venv with the `herd` package installed, or `None` (after printing `SKIPPED:`) where no
/// suitable CPython exists and `HERD_REQUIRE_PYTHON` is not `1`.
pub(crate) fn package(test: &str) -> Option<PathBuf> {
    static SETUP: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    available(SETUP.get_or_init(setup_package), test)
}

/// The bridge, or `None` (after printing `SKIPPED:`) where no libpython exists.
pub(crate) fn bridge(test: &str) -> Option<Bridge> {
    static SETUP: OnceLock<Result<Bridge, String>> = OnceLock::new();
    available(SETUP.get_or_init(setup), test)
}

/// A setup's result for `test`: the value, a skip (`None`, `SKIPPED:` printed) where Python is
/// missing, or a panic where `HERD_REQUIRE_PYTHON=1` says it must not be.
fn available<T: Clone>(setup: &Result<T, String>, test: &str) -> Option<T> {
    match setup {
        Ok(v) => Some(v.clone()),
        Err(why) if std::env::var("HERD_REQUIRE_PYTHON").as_deref() == Ok("1") => {
            panic!("HERD_REQUIRE_PYTHON=1 but {why}")
        }
        Err(why) => {
            eprintln!("SKIPPED: {test}: {why}");
            None
        }
    }
}
