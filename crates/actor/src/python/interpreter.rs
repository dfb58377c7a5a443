//! The embedded interpreter, set up once per process: the venv's site-packages, numpy and
//! gymnasium imported, the helper module (`bridge.py`) loaded; and Python exceptions turned
//! into [`HerdError::EnvFailed`] with their tracebacks.

use std::ffi::CString;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use herd_core::HerdError;
use pyo3::prelude::*;
use pyo3::types::PyModule;

/// The helper module's source (one file, read by `PyModule::from_code`).
const BRIDGE_PY: &str = include_str!("bridge.py");

/// The interpreter as it was set up.
#[derive(Debug)]
pub(crate) struct Interpreter {
    /// The loaded `bridge.py`.
    pub(crate) helper: Py<PyModule>,
    /// The venv whose site-packages were added (None: the interpreter's own paths only).
    pub(crate) venv: Option<PathBuf>,
}

static INTERPRETER: OnceLock<Result<Interpreter, String>> = OnceLock::new();

/// The venv to use: the explicit one, else `VIRTUAL_ENV` (which an embedded interpreter does
/// not read by itself).
fn chosen_venv(explicit: Option<&Path>) -> Option<PathBuf> {
    explicit
        .map(Path::to_path_buf)
        .or_else(|| std::env::var_os("VIRTUAL_ENV").filter(|v| !v.is_empty()).map(PathBuf::from))
}

/// The interpreter, set up on first use with `venv` (or `VIRTUAL_ENV`). There is one per
/// process: asking later for a different venv is an error naming both.
pub(crate) fn interpreter(env: &str, venv: Option<&Path>) -> Result<&'static Interpreter, HerdError> {
    let wanted = chosen_venv(venv);
    let setup = INTERPRETER.get_or_init(|| set_up(wanted.clone()));
    let interp = setup
        .as_ref()
        .map_err(|message| HerdError::EnvFailed { env: env.to_string(), message: message.clone() })?;
    if venv.is_some() && interp.venv != wanted {
        return Err(HerdError::EnvFailed {
            env: env.to_string(),
            message: format!(
                "the embedded Python was already set up with venv {:?} in this process; it cannot \
                 switch to {:?} (one interpreter per process)",
                interp.venv, wanted
            ),
        });
    }
    Ok(interp)
}

fn set_up(venv: Option<PathBuf>) -> Result<Interpreter, String> {
    Python::attach(|py| {
        let code = CString::new(BRIDGE_PY).map_err(|e| format!("bridge.py: {e}"))?;
        let helper = PyModule::from_code(py, &code, c"herd_gym_bridge.py", c"herd_gym_bridge")
            .map_err(|e| format!("loading the bridge helper: {}", format_py_err(py, &e)))?;
        let venv_arg = venv.as_ref().map(|p| p.to_string_lossy().into_owned());
        let result = helper
            .getattr("setup")
            .and_then(|f| f.call1((venv_arg,)))
            .and_then(|r| {
                r.extract::<(String, String, String, Option<String>, Option<String>, Option<String>)>()
            })
            .map_err(|e| format!("setting up the embedded Python: {}", format_py_err(py, &e)))?;
        let (version, executable, prefix, site_dir, gym_version, import_error) = result;
        let version = version.replace('\n', " ");
        let searched = match (&venv, &site_dir) {
            (Some(v), Some(s)) => format!("the venv {} ({s})", v.display()),
            _ => "no venv (neither GymOptions::venv nor VIRTUAL_ENV is set)".to_string(),
        };
        let Some(gym_version) = gym_version else {
            let pip = match &venv {
                Some(v) => format!("{}/bin/pip install gymnasium==1.4.0", v.display()),
                None => "python3.X -m venv VENV && VENV/bin/pip install gymnasium==1.4.0, then set \
                         VIRTUAL_ENV=VENV (or GymOptions::venv)"
                    .to_string(),
            };
            return Err(format!(
                "gymnasium (or numpy) is not importable ({}) by the embedded Python {version} \
                 (sys.executable {executable}, prefix {prefix}); searched {searched} and the \
                 interpreter's own site-packages. Install it: {pip}",
                import_error.unwrap_or_default()
            ));
        };
        tracing::info!(
            python = %version,
            executable = %executable,
            prefix = %prefix,
            venv = %searched,
            gymnasium = %gym_version,
            "Gymnasium bridge: embedded Python ready"
        );
        Ok(Interpreter { helper: helper.unbind(), venv })
    })
}

/// A Python exception as text: its formatted traceback (`traceback.format_exception`), or its
/// `str` if even that fails.
pub(crate) fn format_py_err(py: Python<'_>, err: &PyErr) -> String {
    // The traceback is passed apart: in Python 3.11 a fetched exception does not carry its
    // `__traceback__`.
    let formatted = py
        .import("traceback")
        .and_then(|tb| tb.getattr("format_exception"))
        .and_then(|f| f.call1((err.get_type(py), err.value(py), err.traceback(py))))
        .and_then(|lines| lines.extract::<Vec<String>>());
    match formatted {
        Ok(lines) => lines.concat().trim_end().to_string(),
        Err(_) => err.to_string(),
    }
}

/// [`HerdError::EnvFailed`] for a Python exception raised while `what` (e.g. "step").
pub(crate) fn env_failed(py: Python<'_>, env: &str, what: &str, err: &PyErr) -> HerdError {
    HerdError::EnvFailed { env: env.to_string(), message: format!("{what}: {}", format_py_err(py, err)) }
}
