//! Checkpoints: one safetensors file per save, holding the model's parameters and buffers under
//! their PyTorch `state_dict` names (`encoder.layer1.0.conv1.weight`), the optimizer moments
//! under `optimizer.…`, and in the header metadata the model kind, the step and the resolved
//! config. Writes are atomic; loading refuses a truncated or foreign file, a checkpoint of
//! another model kind, a missing tensor and a wrong shape, each with an error naming it.
use crate::fsutil::write_atomic;
use safetensors::tensor::{Dtype, SafeTensors};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use tch::{Kind, Tensor};

/// The format tag written into every checkpoint's metadata.
pub const FORMAT: &str = "md4all-checkpoint-1";
const KEY_FORMAT: &str = "format";
const KEY_KIND: &str = "model_kind";
const KEY_STEP: &str = "step";
const KEY_CONFIG: &str = "config";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("cannot read checkpoint {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("cannot write checkpoint {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    #[error("{path} is not a readable safetensors checkpoint (truncated or another format): {cause}")]
    Corrupt { path: PathBuf, cause: String },
    #[error("{path} is a safetensors file but not an md4all checkpoint (no '{FORMAT}' format tag)")]
    Foreign { path: PathBuf },
    #[error("{path} holds a '{found}' checkpoint, but a '{expected}' one is needed")]
    WrongKind { path: PathBuf, expected: String, found: String },
    #[error("{path} lacks tensor '{name}' (was it saved by another model or size?)")]
    MissingTensor { path: PathBuf, name: String },
    #[error("{path}: tensor '{name}' has shape {found:?}, but the model expects {expected:?} (another model width or size?)")]
    WrongShape { path: PathBuf, name: String, expected: Vec<i64>, found: Vec<i64> },
    #[error("{path}: tensor '{name}' has dtype {found}, which md4all does not store")]
    UnsupportedDtype { path: PathBuf, name: String, found: String },
    #[error("tensor '{name}' has kind {kind:?}, which safetensors cannot store here")]
    UnsupportedKind { name: String, kind: Kind },
    #[error("{path}: bad metadata '{key}': {cause}")]
    Metadata { path: PathBuf, key: String, cause: String },
}

fn dtype_of(kind: Kind) -> Option<Dtype> {
    Some(match kind {
        Kind::Float => Dtype::F32,
        Kind::Double => Dtype::F64,
        Kind::Half => Dtype::F16,
        Kind::BFloat16 => Dtype::BF16,
        Kind::Int64 => Dtype::I64,
        Kind::Int => Dtype::I32,
        Kind::Int16 => Dtype::I16,
        Kind::Int8 => Dtype::I8,
        Kind::Uint8 => Dtype::U8,
        Kind::Bool => Dtype::BOOL,
        _ => return None,
    })
}

fn kind_of(dtype: Dtype) -> Option<Kind> {
    Some(match dtype {
        Dtype::F32 => Kind::Float,
        Dtype::F64 => Kind::Double,
        Dtype::F16 => Kind::Half,
        Dtype::BF16 => Kind::BFloat16,
        Dtype::I64 => Kind::Int64,
        Dtype::I32 => Kind::Int,
        Dtype::I16 => Kind::Int16,
        Dtype::I8 => Kind::Int8,
        Dtype::U8 => Kind::Uint8,
        Dtype::BOOL => Kind::Bool,
        _ => return None,
    })
}

/// The raw bytes of a tensor, in its own dtype, as stored by safetensors (little endian).
pub fn tensor_bytes(t: &Tensor) -> Vec<u8> {
    let t = t.detach().to_device(tch::Device::Cpu).contiguous();
    let numel = t.numel();
    let mut buf = vec![0u8; numel * t.kind().elt_size_in_bytes()];
    t.copy_data_u8(&mut buf, numel);
    buf
}

/// A safetensors file's header metadata and its tensors by name.
pub type SafetensorsContent = (BTreeMap<String, String>, BTreeMap<String, Tensor>);

/// Every tensor of a safetensors file (on the CPU, in its own dtype) and its header metadata,
/// whatever wrote it: a checkpoint of this toolkit or another tool's file.
pub fn read_safetensors(path: &Path) -> Result<SafetensorsContent, CheckpointError> {
    let bytes = std::fs::read(path).map_err(|source| CheckpointError::Io { path: path.into(), source })?;
    let corrupt = |cause: String| CheckpointError::Corrupt { path: path.into(), cause };
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| corrupt(e.to_string()))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| corrupt(e.to_string()))?;
    let metadata: BTreeMap<String, String> =
        header.metadata().clone().unwrap_or_default().into_iter().collect();
    let mut tensors = BTreeMap::new();
    for (name, view) in st.tensors() {
        let kind = kind_of(view.dtype()).ok_or_else(|| CheckpointError::UnsupportedDtype {
            path: path.into(),
            name: name.clone(),
            found: format!("{:?}", view.dtype()),
        })?;
        let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        let t = Tensor::f_from_data_size(view.data(), &shape, kind).map_err(|e| corrupt(e.to_string()))?;
        tensors.insert(name, t);
    }
    Ok((metadata, tensors))
}

/// The safetensors bytes of `tensors` and `metadata`, the same bytes for the same content: the
/// header lists the metadata and the tensors in sorted order (the `safetensors` crate's writer
/// takes a HashMap, whose order varies from run to run). Tensors are laid out by decreasing
/// element size, then by name, so each stays aligned to its element size, as that writer does.
pub fn safetensors_bytes(
    metadata: &HashMap<String, String>,
    tensors: &[(String, Tensor)],
) -> Result<Vec<u8>, CheckpointError> {
    let mut raw = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let dtype = dtype_of(t.kind())
            .ok_or_else(|| CheckpointError::UnsupportedKind { name: name.clone(), kind: t.kind() })?;
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        raw.push((name.as_str(), dtype, shape, tensor_bytes(t)));
    }
    raw.sort_by(|a, b| b.1.bitsize().cmp(&a.1.bitsize()).then(a.0.cmp(b.0)));
    let mut header = serde_json::Map::new();
    if !metadata.is_empty() {
        let sorted: BTreeMap<&String, &String> = metadata.iter().collect();
        header.insert("__metadata__".into(), serde_json::json!(sorted));
    }
    let mut offset = 0usize;
    for (name, dtype, shape, bytes) in &raw {
        let entry = serde_json::json!({"dtype": dtype, "shape": shape, "data_offsets": [offset, offset + bytes.len()]});
        if header.insert(name.to_string(), entry).is_some() {
            return Err(CheckpointError::Corrupt {
                path: PathBuf::new(),
                cause: format!("tensor '{name}' given twice"),
            });
        }
        offset += bytes.len();
    }
    let mut json =
        serde_json::to_vec(&serde_json::Value::Object(header)).expect("JSON of strings and numbers");
    json.resize(json.len().div_ceil(8) * 8, b' ');
    let mut out = Vec::with_capacity(8 + json.len() + offset);
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    for (_, _, _, bytes) in &raw {
        out.extend_from_slice(bytes);
    }
    Ok(out)
}

/// Writes `tensors` and `metadata` as a safetensors file ([`safetensors_bytes`]), atomically
/// (temporary file, then rename), creating the parent folder.
pub fn write_safetensors(
    path: &Path,
    metadata: HashMap<String, String>,
    tensors: &[(String, Tensor)],
) -> Result<(), CheckpointError> {
    let bytes = safetensors_bytes(&metadata, tensors)?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .map_err(|source| CheckpointError::Write { path: path.into(), source })?;
    }
    write_atomic(path, &bytes).map_err(|source| CheckpointError::Write { path: path.into(), source })
}

/// A loaded checkpoint: its tensors (on the CPU) and its metadata.
#[derive(Debug)]
pub struct Checkpoint {
    pub path: PathBuf,
    pub kind: String,
    pub step: u64,
    /// The run's resolved config (TOML), as written when the checkpoint was saved.
    pub config: String,
    pub metadata: BTreeMap<String, String>,
    pub tensors: BTreeMap<String, Tensor>,
}

impl Checkpoint {
    /// Writes a checkpoint atomically (temporary file, then rename).
    pub fn save(
        path: &Path,
        kind: &str,
        step: u64,
        config: &str,
        extra_metadata: &BTreeMap<String, String>,
        tensors: &[(String, Tensor)],
    ) -> Result<(), CheckpointError> {
        let mut metadata: HashMap<String, String> =
            extra_metadata.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        metadata.insert(KEY_FORMAT.into(), FORMAT.into());
        metadata.insert(KEY_KIND.into(), kind.into());
        metadata.insert(KEY_STEP.into(), step.to_string());
        metadata.insert(KEY_CONFIG.into(), config.into());
        write_safetensors(path, metadata, tensors)
    }

    /// Reads a checkpoint; `expected_kind` (if given) must match the saved model kind.
    pub fn load(path: &Path, expected_kind: Option<&str>) -> Result<Self, CheckpointError> {
        let (metadata, tensors) = read_safetensors(path)?;
        if metadata.get(KEY_FORMAT).map(String::as_str) != Some(FORMAT) {
            return Err(CheckpointError::Foreign { path: path.into() });
        }
        let kind = metadata.get(KEY_KIND).cloned().unwrap_or_default();
        if let Some(expected) = expected_kind {
            if kind != expected {
                return Err(CheckpointError::WrongKind {
                    path: path.into(),
                    expected: expected.into(),
                    found: kind,
                });
            }
        }
        let step = metadata
            .get(KEY_STEP)
            .map(|s| s.parse::<u64>())
            .transpose()
            .map_err(|e| CheckpointError::Metadata {
                path: path.into(),
                key: KEY_STEP.into(),
                cause: e.to_string(),
            })?
            .unwrap_or(0);
        let config = metadata.get(KEY_CONFIG).cloned().unwrap_or_default();
        Ok(Self { path: path.into(), kind, step, config, metadata, tensors })
    }

    /// The run config the checkpoint was saved with, parsed from its TOML metadata.
    pub fn config<T: serde::de::DeserializeOwned>(&self) -> Result<T, CheckpointError> {
        toml::from_str(&self.config).map_err(|e| CheckpointError::Metadata {
            path: self.path.clone(),
            key: KEY_CONFIG.into(),
            cause: e.to_string(),
        })
    }

    /// The tensor `name`, with the shape `expected` (when given) checked.
    pub fn tensor(&self, name: &str, expected: Option<&[i64]>) -> Result<&Tensor, CheckpointError> {
        let t = self
            .tensors
            .get(name)
            .ok_or_else(|| CheckpointError::MissingTensor { path: self.path.clone(), name: name.into() })?;
        if let Some(expected) = expected {
            if t.size() != expected {
                return Err(CheckpointError::WrongShape {
                    path: self.path.clone(),
                    name: name.into(),
                    expected: expected.to_vec(),
                    found: t.size(),
                });
            }
        }
        Ok(t)
    }

    /// Copies this checkpoint's tensors into every variable of `vs` (parameters and buffers),
    /// keeping each variable's device and dtype. All names and shapes are checked before any
    /// variable is written, so a refused checkpoint leaves the model untouched.
    pub fn load_into(&self, vs: &tch::nn::VarStore) -> Result<(), CheckpointError> {
        let mut variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        variables.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, var) in &variables {
            self.tensor(name, Some(&var.size()))?;
        }
        tch::no_grad(|| {
            for (name, var) in &mut variables {
                let src = &self.tensors[name.as_str()];
                var.copy_(&src.to_kind(var.kind()).to_device(var.device()));
            }
        });
        Ok(())
    }
}

/// Every variable of a VarStore under its PyTorch name, sorted, ready for [`Checkpoint::save`].
pub fn named_variables(vs: &tch::nn::VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// `step-00001234.safetensors`: the file name of the checkpoint taken after `step` steps.
pub fn file_name(step: u64) -> String {
    format!("step-{step:08}.safetensors")
}

/// Every checkpoint in `dir` as (step, path), by step (ignores temporary files); empty when the
/// folder is missing.
pub fn list_in(dir: &Path) -> Vec<(u64, PathBuf)> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut v: Vec<(u64, PathBuf)> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let step: u64 = name.strip_prefix("step-")?.strip_suffix(".safetensors")?.parse().ok()?;
            Some((step, e.path()))
        })
        .collect();
    v.sort();
    v
}

/// The checkpoint of the highest step in `dir`, if any (ignores temporary files).
pub fn latest_in(dir: &Path) -> Option<PathBuf> {
    list_in(dir).pop().map(|(_, p)| p)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn;

    fn model(vs: &nn::Path) -> (nn::Linear, nn::BatchNorm) {
        (nn::linear(vs / "fc", 3, 2, Default::default()), nn::batch_norm1d(vs / "bn", 2, Default::default()))
    }

    fn save_model(path: &Path, vs: &nn::VarStore, kind: &str) {
        Checkpoint::save(path, kind, 12, "a = 1\n", &BTreeMap::new(), &named_variables(vs)).unwrap();
    }

    #[test]
    fn round_trip_keeps_names_values_and_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.safetensors");
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let _m = model(&vs.root());
        save_model(&path, &vs, "toy");
        let ck = Checkpoint::load(&path, Some("toy")).unwrap();
        assert_eq!(ck.step, 12);
        assert_eq!(ck.config, "a = 1\n");
        let names: Vec<&str> = ck.tensors.keys().map(String::as_str).collect();
        assert_eq!(
            names,
            ["bn.bias", "bn.running_mean", "bn.running_var", "bn.weight", "fc.bias", "fc.weight"]
        );
        let vs2 = nn::VarStore::new(tch::Device::Cpu);
        let _m2 = model(&vs2.root());
        ck.load_into(&vs2).unwrap();
        for (name, t) in named_variables(&vs) {
            assert!(t.equal(&vs2.variables()[&name]), "{name} differs");
        }
    }

    #[test]
    fn equal_checkpoints_are_equal_bytes() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let _m = model(&vs.root());
        let tensors = named_variables(&vs);
        let mut reversed = tensors.iter().map(|(n, t)| (n.clone(), t.shallow_clone())).collect::<Vec<_>>();
        reversed.reverse();
        let meta = |keys: &[&str]| keys.iter().map(|k| (k.to_string(), format!("value of {k}"))).collect();
        // Twenty HashMaps of the same content iterate in different orders; the bytes do not change.
        let first = safetensors_bytes(&meta(&["a", "b", "c", "d", "e", "f"]), &tensors).unwrap();
        for _ in 0..20 {
            assert_eq!(safetensors_bytes(&meta(&["f", "e", "d", "c", "b", "a"]), &reversed).unwrap(), first);
        }
        // What the safetensors crate reads back: every tensor and the metadata.
        let st = SafeTensors::deserialize(&first).unwrap();
        assert_eq!(st.len(), tensors.len());
        let (_, header) = SafeTensors::read_metadata(&first).unwrap();
        assert_eq!(header.metadata().as_ref().unwrap()["c"], "value of c");
        for (name, t) in &tensors {
            let v = st.tensor(name).unwrap();
            assert_eq!(v.data(), tensor_bytes(t).as_slice(), "{name}");
        }
        assert_eq!(u64::from_le_bytes(first[..8].try_into().unwrap()) % 8, 0, "header padded to 8 bytes");
    }

    #[test]
    fn refuses_truncated_foreign_wrong_kind_missing_and_wrong_shape() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.safetensors");
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let _m = model(&vs.root());
        save_model(&path, &vs, "toy");
        let bytes = std::fs::read(&path).unwrap();

        let truncated = dir.path().join("truncated.safetensors");
        std::fs::write(&truncated, &bytes[..bytes.len() - 7]).unwrap();
        let e = Checkpoint::load(&truncated, None).unwrap_err().to_string();
        assert!(e.contains("truncated.safetensors") && e.contains("not a readable safetensors"), "{e}");

        let garbage = dir.path().join("garbage.safetensors");
        std::fs::write(&garbage, b"this is not a checkpoint at all").unwrap();
        assert!(matches!(Checkpoint::load(&garbage, None), Err(CheckpointError::Corrupt { .. })));

        let foreign = dir.path().join("foreign.safetensors");
        let t = Tensor::zeros([2], (Kind::Float, tch::Device::Cpu));
        Tensor::write_safetensors(&[("w", &t)], &foreign).unwrap();
        let e = Checkpoint::load(&foreign, None).unwrap_err();
        assert!(matches!(e, CheckpointError::Foreign { .. }), "{e}");

        let e = Checkpoint::load(&path, Some("depth")).unwrap_err().to_string();
        assert!(e.contains("holds a 'toy' checkpoint, but a 'depth' one"), "{e}");

        let ck = Checkpoint::load(&path, Some("toy")).unwrap();
        let wider = nn::VarStore::new(tch::Device::Cpu);
        let _w = nn::linear(wider.root() / "fc", 4, 2, Default::default());
        let e = ck.load_into(&wider).unwrap_err().to_string();
        assert!(e.contains("'fc.weight' has shape [2, 3], but the model expects [2, 4]"), "{e}");

        let other = nn::VarStore::new(tch::Device::Cpu);
        let _o = nn::linear(other.root() / "head", 3, 2, Default::default());
        let e = ck.load_into(&other).unwrap_err().to_string();
        assert!(e.contains("lacks tensor 'head."), "{e}");
    }

    #[test]
    fn latest_checkpoint_is_the_highest_step() {
        let dir = tempfile::tempdir().unwrap();
        for step in [5u64, 120, 40] {
            std::fs::write(dir.path().join(file_name(step)), b"x").unwrap();
        }
        std::fs::write(dir.path().join(".step-00000999.safetensors.tmp-1"), b"x").unwrap();
        assert_eq!(latest_in(dir.path()).unwrap().file_name().unwrap(), "step-00000120.safetensors");
    }
}
