//! Where the Gymnasium bridge joins the actor: built with the `python` feature, a `gym:` id
//! gets a `GymProvider` configured as the learner's `[env]` says (imports, kwargs,
//! vectorisation) and with the actor's Python virtual environment. Without the feature a
//! `gym:` id is an unknown id whose error says which build to use.

use herd_core::env::{BridgeOptions, EnvRegistry};

use crate::ActorOptions;

/// Adds the Gymnasium bridge to `registry` for a `gym:` id, unless it already has one.
#[cfg(feature = "python")]
pub(crate) fn add_provider(
    registry: &mut EnvRegistry,
    id: &str,
    bridge: &BridgeOptions,
    opts: &ActorOptions,
) -> herd_core::Result<()> {
    if !id.starts_with("gym:") || registry.prefixes().any(|p| p == "gym:") {
        return Ok(());
    }
    let options = crate::python::GymOptions {
        imports: bridge.imports.clone(),
        kwargs_json: bridge.kwargs_json.clone(),
        vectorization: bridge.vectorization,
        venv: opts.python_venv.clone(),
    };
    registry.add_provider(std::sync::Arc::new(crate::python::GymProvider::new(options)))?;
    Ok(())
}

/// Without the `python` feature there is no bridge to add.
#[cfg(not(feature = "python"))]
pub(crate) fn add_provider(
    _registry: &mut EnvRegistry,
    _id: &str,
    _bridge: &BridgeOptions,
    _opts: &ActorOptions,
) -> herd_core::Result<()> {
    Ok(())
}
