//! A network file for team sizes no shipped network drives yet, shared by
//! the guided-play tests and the decision-time bench.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use cpl_common::checkpoint::{Sidecar, read_sidecar, write_checkpoint};
use cpl_common::nets::AgentNet;

/// A stage-3 checkpoint of `models/cpl-16`'s shape and inputs but a
/// one-hot index `agents` wide and fresh random weights: what guided play
/// is checked with at team sizes no shipped network drives yet. Whether
/// its moves are conflict-free does not depend on the weights.
pub fn random_network(dir: &Path, agents: usize) -> PathBuf {
    let shipped = read_sidecar(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/cpl-16.safetensors")).unwrap();
    let sidecar = Sidecar { agents, learner: serde_json::Value::Null, weights_crc32: None, ..shipped };
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    AgentNet::new(vb.pp("agent"), &sidecar.model, sidecar.layout()).unwrap();
    let raw = dir.join("raw.safetensors");
    varmap.save(&raw).unwrap();
    let path = dir.join(format!("random-{agents}.safetensors"));
    write_checkpoint(&path, &std::fs::read(&raw).unwrap(), &sidecar).unwrap();
    path
}

