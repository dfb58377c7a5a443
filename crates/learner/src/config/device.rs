//! `learner.device`: where the trainer's networks live, by name.
//!
//! `"cpu"`, or `"cuda:N"` (`"cuda"` is GPU 0) in a herd built with `--features cuda`
//! (Candle's CUDA backend; it needs the CUDA toolkit to build and an NVIDIA driver to run).
//! The name is checked when the config loads, so a CPU build refuses `"cuda:0"` before any
//! process starts; the device itself is opened when the algorithm is built.

use candle_core::Device;

use crate::error::{LearnerError, Result};

/// A parsed `learner.device`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceName {
    /// The host CPU.
    Cpu,
    /// CUDA GPU number N.
    Cuda(usize),
}

/// Parses a device name; the error says what is allowed (and, for a GPU in a build without
/// CUDA, how to get one).
pub fn parse(name: &str) -> std::result::Result<DeviceName, &'static str> {
    let device = match name {
        "cpu" => DeviceName::Cpu,
        "cuda" => DeviceName::Cuda(0),
        _ => match name.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(n)) => DeviceName::Cuda(n),
            _ => return Err("\"cpu\" or \"cuda:N\" (N: the GPU's index)"),
        },
    };
    if device != DeviceName::Cpu && !cfg!(feature = "cuda") {
        return Err("\"cpu\": this herd was built without CUDA (build it with `--features cuda`)");
    }
    Ok(device)
}

/// Opens the device a config names (checked by [`parse`] when the config loaded).
pub fn open(name: &str) -> Result<Device> {
    let bad = |why: String| LearnerError::Config(format!("learner.device = {name:?}: {why}"));
    match parse(name).map_err(|allowed| bad(format!("expected {allowed}")))? {
        DeviceName::Cpu => Ok(Device::Cpu),
        DeviceName::Cuda(n) => Device::new_cuda(n).map_err(|e| bad(format!("cannot open GPU {n}: {e}"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_a_cpu_build_refuses_a_gpu_with_the_way_to_get_one() {
        assert_eq!(parse("cpu"), Ok(DeviceName::Cpu));
        assert!(matches!(open("cpu"), Ok(Device::Cpu)));
        for bad in ["", "gpu", "cuda:", "cuda:x", "cuda:-1", "CPU", "cpu:0"] {
            assert_eq!(parse(bad), Err("\"cpu\" or \"cuda:N\" (N: the GPU's index)"), "{bad:?}");
        }
        if cfg!(feature = "cuda") {
            assert_eq!(parse("cuda"), Ok(DeviceName::Cuda(0)));
            assert_eq!(parse("cuda:3"), Ok(DeviceName::Cuda(3)));
        } else {
            for gpu in ["cuda", "cuda:0", "cuda:3"] {
                let why = parse(gpu).unwrap_err();
                assert!(why.contains("--features cuda"), "{gpu}: {why}");
                let err = open(gpu).unwrap_err().to_string();
                assert!(err.contains("learner.device") && err.contains("--features cuda"), "{err}");
            }
        }
    }
}
