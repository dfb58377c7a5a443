//! Named trainable parameters and their safetensors file format.
//!
//! A [`ParamStore`] keeps every trainable tensor under a stable dotted name
//! (`actor.0.weight`, …) in sorted order, so that optimiser state, checkpoints and weight
//! broadcasts line up by name. Files carry one metadata entry, `herd`, whose value is the
//! canonical JSON of a [`FileHeader`] (the format, its version and the architecture), so that
//! the same parameters always serialise to the same bytes.

use std::collections::{BTreeMap, HashMap};

use candle_core::safetensors::Load;
use candle_core::{Device, Tensor, Var};
use serde::{Deserialize, Serialize};

pub use crate::io::{read_file, write_atomic};
use crate::{HerdError, Result};

/// The metadata key of herd's files.
const META_KEY: &str = "herd";

/// What every herd safetensors file says about itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileHeader {
    /// What the file holds: `"herd-policy"`, `"herd-qnet"`, `"herd-optimizer"`, ….
    pub format: String,
    /// Version of that format; a reader refuses versions it does not know.
    pub format_version: u32,
    /// The architecture or hyperparameters, as JSON (a `PolicySpec`, `QNetSpec`, …).
    pub spec: serde_json::Value,
}

impl FileHeader {
    /// The header of a `format` file at `version` whose architecture is `spec`.
    pub fn with_spec<S: Serialize>(format: &str, version: u32, spec: &S) -> Result<Self> {
        Ok(Self {
            format: format.into(),
            format_version: version,
            spec: serde_json::to_value(spec)
                .map_err(|e| HerdError::format(format, format!("cannot encode spec: {e}")))?,
        })
    }
}

/// The architecture a `format` file at `version` records, after checking its format and
/// version; `source` names the file in errors.
pub fn read_spec<S: for<'de> Deserialize<'de>>(
    bytes: &[u8],
    source: &str,
    format: &str,
    version: u32,
) -> Result<S> {
    let (header, _) = decode(bytes, source)?;
    expect_format(&header, format, version, source)?;
    serde_json::from_value(header.spec)
        .map_err(|e| HerdError::format(source, format!("invalid {format} spec: {e}")))
}

/// Trainable parameters by name, all on one device.
#[derive(Debug, Clone)]
pub struct ParamStore {
    vars: BTreeMap<String, Var>,
    device: Device,
}

impl Default for ParamStore {
    fn default() -> Self {
        Self::on(&Device::Cpu)
    }
}

impl ParamStore {
    /// An empty store on the CPU.
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty store whose parameters will live on `device`.
    pub fn on(device: &Device) -> Self {
        Self { vars: BTreeMap::new(), device: device.clone() }
    }

    /// Where the parameters live.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Adds a parameter initialised from `data` (row-major, f32) with `shape`.
    pub fn add(&mut self, name: impl Into<String>, data: Vec<f32>, shape: &[usize]) -> Result<Tensor> {
        let var = Var::from_vec(data, shape, &self.device)?;
        let t = var.as_tensor().clone();
        self.vars.insert(name.into(), var);
        Ok(t)
    }

    /// Parameters in name order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.vars.iter().map(|(k, v)| (k.as_str(), v))
    }

    /// The parameter called `name`.
    pub fn get(&self, name: &str) -> Option<&Var> {
        self.vars.get(name)
    }

    /// Number of parameter tensors.
    pub fn len(&self) -> usize {
        self.vars.len()
    }

    /// Whether the store holds no parameters.
    pub fn is_empty(&self) -> bool {
        self.vars.is_empty()
    }

    /// Total number of scalars.
    pub fn num_scalars(&self) -> usize {
        self.vars.values().map(|v| v.elem_count()).sum()
    }

    /// Copies every parameter of `other` into this store's parameters of the same name and
    /// shape (a target network update, or receiving broadcast weights).
    pub fn copy_from(&self, other: &ParamStore) -> Result<()> {
        self.check_same_layout(other, "ParamStore::copy_from")?;
        for (name, v) in &self.vars {
            v.set(&other.vars[name].as_tensor().to_device(v.device())?)?;
        }
        Ok(())
    }

    /// Polyak averaging: `self ← (1 − τ)·self + τ·other`, parameter by parameter.
    pub fn polyak_from(&self, other: &ParamStore, tau: f64) -> Result<()> {
        self.check_same_layout(other, "ParamStore::polyak_from")?;
        for (name, v) in &self.vars {
            let theirs = other.vars[name].as_tensor().to_device(v.device())?;
            let mixed = ((v.as_tensor() * (1.0 - tau))? + (theirs * tau)?)?;
            v.set(&mixed)?;
        }
        Ok(())
    }

    fn check_same_layout(&self, other: &ParamStore, op: &'static str) -> Result<()> {
        let mine: Vec<_> = self.vars.iter().map(|(k, v)| (k, v.dims().to_vec())).collect();
        let theirs: Vec<_> = other.vars.iter().map(|(k, v)| (k, v.dims().to_vec())).collect();
        if mine != theirs {
            return Err(HerdError::shape(op, format!("parameters {mine:?} vs {theirs:?}")));
        }
        Ok(())
    }

    /// Serialises the parameters plus `extra` tensors (normaliser statistics, …) with a header.
    pub fn to_bytes(&self, header: &FileHeader, extra: &[(String, Tensor)]) -> Result<Vec<u8>> {
        let mut tensors: Vec<(String, Tensor)> =
            self.vars.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
        tensors.extend(extra.iter().cloned());
        encode(header, tensors)
    }

    /// Overwrites every parameter from `bytes`, which must hold exactly the same names and
    /// shapes; returns the file's header and the tensors that are not parameters.
    pub fn load_bytes(&self, bytes: &[u8], source: &str) -> Result<(FileHeader, HashMap<String, Tensor>)> {
        let (header, mut tensors) = decode(bytes, source)?;
        for (name, var) in &self.vars {
            let t = tensors
                .remove(name)
                .ok_or_else(|| HerdError::format(source, format!("missing parameter {name:?}")))?;
            if t.dims() != var.dims() {
                return Err(HerdError::format(
                    source,
                    format!("parameter {name:?} has shape {:?}, expected {:?}", t.dims(), var.dims()),
                ));
            }
            var.set(&t.to_dtype(var.dtype())?.to_device(var.device())?)?;
        }
        Ok((header, tensors))
    }
}

/// Encodes named tensors with a header as safetensors bytes (tensors sorted by name).
pub fn encode(header: &FileHeader, mut tensors: Vec<(String, Tensor)>) -> Result<Vec<u8>> {
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let json = serde_json::to_string(header)
        .map_err(|e| HerdError::format(&header.format, format!("cannot encode header: {e}")))?;
    let meta = HashMap::from([(META_KEY.to_string(), json)]);
    safetensors::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), Some(meta))
        .map_err(|e| HerdError::format(&header.format, format!("cannot serialise: {e}")))
}

/// Decodes safetensors bytes written by [`encode`] into its header and tensors.
pub fn decode(bytes: &[u8], source: &str) -> Result<(FileHeader, HashMap<String, Tensor>)> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| HerdError::format(source, format!("not a safetensors file: {e}")))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| HerdError::format(source, format!("unreadable header: {e}")))?;
    let json = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(META_KEY))
        .ok_or_else(|| HerdError::format(source, "no herd metadata: not a file written by herd"))?;
    let header: FileHeader = serde_json::from_str(json)
        .map_err(|e| HerdError::format(source, format!("invalid herd metadata: {e}")))?;
    let mut tensors = HashMap::new();
    for (name, view) in st.tensors() {
        tensors.insert(name, view.load(&Device::Cpu)?);
    }
    Ok((header, tensors))
}

/// Checks that a header is of the expected format and a known version.
pub fn expect_format(header: &FileHeader, format: &str, version: u32, source: &str) -> Result<()> {
    if header.format != format {
        return Err(HerdError::format(source, format!("holds a {:?}, expected a {format:?}", header.format)));
    }
    if header.format_version != version {
        return Err(HerdError::format(
            source,
            format!(
                "{format} format version {} is not supported (this build reads version {version})",
                header.format_version
            ),
        ));
    }
    Ok(())
}
