//! Weight files: strict loading of safetensors files and of the authors' PyTorch
//! `.pth` checkpoints, and saving with the config in the metadata.
//!
//! Metadata written (and read) by this project:
//! * `mtft.config`: the whole [`Config`] as JSON;
//! * `mtft.preset`, `mtft.variant`: the same, readable at a glance;
//! * anything else the caller passes (the training record, for example);
//! * `mtft.members`, in an ensemble file only: how many networks it holds after the
//!   first. Network `k` (from 1) has its tensors and its metadata keys under the prefix
//!   `member{k}.` (its config is `member{k}.mtft.config`); the first network is stored
//!   as a model file stores it. [`load`] reads files of one network, [`load_networks`]
//!   ensembles too.
//!
//! A file without `mtft.config` (an imported checkpoint, a file from another tool)
//! needs the preset from the caller; the hidden size is then read off `enc_l1.weight`.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use safetensors::{Dtype, SafeTensors};

use crate::batch::write_tensors;
use crate::config::{Config, Preset, Variant};
use crate::error::{Error, Result};
use crate::model::nn::to_f32;

pub const CONFIG_KEY: &str = "mtft.config";
pub const VARIANT_KEY: &str = "mtft.variant";
/// An ensemble file's count of networks after the first.
pub const MEMBERS_KEY: &str = "mtft.members";
/// The most networks one file may hold: a bound on what a forged count can ask for.
pub const MAX_NETWORKS: usize = 16;

/// One network of a weight file: its config and its tensors by checkpoint key.
pub type Network = (Config, HashMap<String, Tensor>);

/// The prefix of network `k`'s tensors and metadata keys in an ensemble file (none for
/// the first, so that it reads as a model file).
pub fn member_prefix(k: usize) -> String {
    if k == 0 {
        String::new()
    } else {
        format!("member{k}.")
    }
}
use crate::batch::PRESET_KEY;

/// Tensors released checkpoints carry that the forward pass does not use.
const UNUSED: &[&str] = &["enc_l5.weight", "enc_l5.bias"];

/// What the caller knows about a weight file beyond its metadata.
#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    /// Required when the file has no `mtft.config`/`mtft.preset` metadata; must agree
    /// with it otherwise.
    pub preset: Option<Preset>,
    /// For files without metadata that are not MTFT (the ablations).
    pub variant: Option<Variant>,
}

/// How to store the weights.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Storage {
    #[default]
    F32,
    /// Half the size; loading converts back to f32. The history skip's statistics
    /// (`dec_skip.input_mean`, `input_std`) stay f32.
    F16,
}

/// Reads a safetensors or `.pth` weight file of one network (chosen by its first
/// bytes), resolves its config and checks every tensor against it. An ensemble file is
/// refused, saying so: what asks for one network (training, conversion) cannot pick one.
pub fn load(path: &Path, options: &LoadOptions) -> Result<Network> {
    let mut networks = load_networks(path, options)?;
    if networks.len() > 1 {
        return Err(Error::Metadata {
            path: path.into(),
            key: MEMBERS_KEY.into(),
            reason: format!(
                "the file is an ensemble of {} networks whose forecasts are averaged; \
                 this needs a file of one network (one of those `mtft ensemble` joined)",
                networks.len()
            ),
        });
    }
    Ok(networks.remove(0))
}

/// Reads a weight file as [`load`] does, and every further network of an ensemble file:
/// each checked against its own config, which must share the first's preset, L and T.
/// Errors about a further network's tensors name them with its prefix.
pub fn load_networks(path: &Path, options: &LoadOptions) -> Result<Vec<Network>> {
    let bytes = crate::files::read_regular(path).map_err(|e| Error::io(path, e))?;
    // torch.save writes a zip archive ("PK"); anything else is taken for safetensors.
    let (tensors, metadata) = if bytes.starts_with(b"PK") {
        (read_pth(path)?, BTreeMap::new())
    } else if bytes.first() == Some(&0x80) && bytes.get(1).is_some_and(|&p| p <= 5) {
        // A bare pickle (protocol 2-5): torch.save before PyTorch 1.6, or with
        // _use_new_zipfile_serialization=False.
        return Err(Error::Pickle {
            path: path.into(),
            reason: "a legacy (non-zip) PyTorch checkpoint; save it again with a \
                     PyTorch of 1.6 or later (torch.save writes a zip archive)"
                .into(),
        });
    } else {
        read_safetensors(path, &bytes)?
    };
    // The tensors are copies: let the file's bytes go before converting them (the
    // allocator keeps freed memory a while, so transient copies add to the peak).
    drop(bytes);
    let count = members_count(path, &metadata)?;
    // Each tensor to its network by prefix; what has none is the first network's (a
    // prefix beyond the count stays there, and the strict check names it).
    let mut parts: Vec<HashMap<String, Tensor>> = vec![HashMap::new(); count + 1];
    for (name, t) in tensors {
        match (1..=count).find(|&k| name.starts_with(&member_prefix(k))) {
            Some(k) => parts[k].insert(name[member_prefix(k).len()..].to_string(), t),
            None => parts[0].insert(name, t),
        };
    }
    let mut networks: Vec<Network> = Vec::with_capacity(count + 1);
    for (k, tensors) in parts.into_iter().enumerate() {
        let prefix = member_prefix(k);
        let config = match networks.first() {
            None => resolve_config(path, &tensors, &metadata, options)?,
            Some((first, _)) => member_config(path, &metadata, k, first)?,
        };
        check(path, &tensors, &config).map_err(|e| prefixed(e, &prefix))?;
        let tensors = tensors
            .into_iter()
            .map(|(k, v)| Ok((k, to_f32(&v)?)))
            .collect::<Result<HashMap<_, _>>>()?;
        check_finite(path, &tensors).map_err(|e| prefixed(e, &prefix))?;
        networks.push((config, tensors));
    }
    Ok(networks)
}

/// The number of networks after the first that the metadata announces (0 without
/// `mtft.members`).
fn members_count(path: &Path, metadata: &BTreeMap<String, String>) -> Result<usize> {
    let Some(text) = metadata.get(MEMBERS_KEY) else {
        return Ok(0);
    };
    match text.trim().parse::<usize>() {
        Ok(n) if (1..MAX_NETWORKS).contains(&n) => Ok(n),
        _ => Err(Error::Metadata {
            path: path.into(),
            key: MEMBERS_KEY.into(),
            reason: format!(
                "{text:?} is not a count of further networks from 1 to {}",
                MAX_NETWORKS - 1
            ),
        }),
    }
}

/// Network `k`'s config in an ensemble file, which must fit the first's.
fn member_config(
    path: &Path,
    metadata: &BTreeMap<String, String>,
    k: usize,
    first: &Config,
) -> Result<Config> {
    let key = format!("{}{CONFIG_KEY}", member_prefix(k));
    let bad = |reason: String| Error::Metadata {
        path: path.into(),
        key: key.clone(),
        reason,
    };
    let json = metadata
        .get(&key)
        .ok_or_else(|| bad(format!("network {k} of the ensemble has no config")))?;
    let c: Config =
        serde_json::from_str(json).map_err(|e| bad(format!("not a valid config: {e}")))?;
    c.validate().map_err(|e| bad(e.to_string()))?;
    fits(first, &c).map_err(bad)?;
    Ok(c)
}

/// Whether a network can be averaged with `first`: the same preset, L and T (the
/// reason, when not).
pub fn fits(first: &Config, other: &Config) -> std::result::Result<(), String> {
    if (other.preset, other.history_len, other.future_len)
        != (first.preset, first.history_len, first.future_len)
    {
        return Err(format!(
            "a network for {} with L = {}, T = {} cannot be averaged with the first, \
             one for {} with L = {}, T = {}",
            other.preset,
            other.history_len,
            other.future_len,
            first.preset,
            first.history_len,
            first.future_len
        ));
    }
    Ok(())
}

/// `e` with the tensor it names under `prefix`, as the file spells it.
fn prefixed(e: Error, prefix: &str) -> Error {
    let with = |name: String| format!("{prefix}{name}");
    match e {
        Error::MissingTensor {
            path,
            name,
            expected,
        } => Error::MissingTensor {
            path,
            name: with(name),
            expected,
        },
        Error::UnexpectedTensor {
            path,
            name,
            found,
            variant,
        } => Error::UnexpectedTensor {
            path,
            name: with(name),
            found,
            variant,
        },
        Error::WrongShape {
            path,
            name,
            expected,
            found,
        } => Error::WrongShape {
            path,
            name: with(name),
            expected,
            found,
        },
        Error::NonFiniteTensor { path, name, what } => Error::NonFiniteTensor {
            path,
            name: with(name),
            what,
        },
        other => other,
    }
}

/// A weight file's metadata as stored (empty for a `.pth` checkpoint, which has none).
pub fn metadata(path: &Path) -> Result<BTreeMap<String, String>> {
    let bytes = crate::files::read_regular(path).map_err(|e| Error::io(path, e))?;
    if bytes.starts_with(b"PK") {
        return Ok(BTreeMap::new());
    }
    let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| Error::Safetensors {
        path: path.into(),
        reason: e.to_string(),
    })?;
    Ok(meta
        .metadata()
        .clone()
        .unwrap_or_default()
        .into_iter()
        .collect())
}

/// Weights holding NaN or infinity would only show later as a non-finite prediction:
/// refuse them at load, naming the tensor (the first by name, for a stable message).
/// A sum tells without copying the weights; only a bad tensor is searched.
fn check_finite(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<()> {
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    for name in names {
        let t = &tensors[name];
        if t.sum_all()?.to_scalar::<f32>()?.is_finite() {
            continue;
        }
        let values = t.flatten_all()?.to_vec1::<f32>()?;
        let what = match values.iter().position(|v| !v.is_finite()) {
            Some(i) => format!("{} at flat index {i}", values[i]),
            None => "values so large that their sum overflows".into(),
        };
        return Err(Error::NonFiniteTensor {
            path: path.into(),
            name: name.clone(),
            what,
        });
    }
    Ok(())
}

/// The tensors of a `torch.save(model.state_dict())` file, without Python. A
/// `module.` prefix (DataParallel) is dropped; a state dict nested under
/// `state_dict` or `model` is found too.
pub fn read_pth(path: &Path) -> Result<HashMap<String, Tensor>> {
    let pickle_error = |e: candle_core::Error| Error::Pickle {
        path: path.into(),
        reason: crate::error::candle_text(&e),
    };
    crate::pth_guard::check(path).map_err(|reason| Error::Pickle {
        path: path.into(),
        reason,
    })?;
    // A panic in candle's reader (a forged pickle) is an error about the file.
    let read = |key: Option<&str>| {
        crate::pth_guard::quietly(|| candle_core::pickle::read_all_with_key(path, key))
            .map_err(|panic| Error::Pickle {
                path: path.into(),
                reason: format!("its pickle is malformed ({panic})"),
            })?
            .map_err(pickle_error)
    };
    let mut tensors = read(None)?;
    for key in ["state_dict", "model"] {
        if !tensors.is_empty() {
            break;
        }
        tensors = read(Some(key))?;
    }
    if tensors.is_empty() {
        return Err(Error::Pickle {
            path: path.into(),
            reason: "it holds no tensors (expected a state_dict of the FMSTF model)".into(),
        });
    }
    Ok(tensors
        .into_iter()
        .map(|(k, v)| (k.strip_prefix("module.").unwrap_or(&k).to_string(), v))
        .collect())
}

fn read_safetensors(
    path: &Path,
    bytes: &[u8],
) -> Result<(HashMap<String, Tensor>, BTreeMap<String, String>)> {
    let bad = |reason: String| Error::Safetensors {
        path: path.into(),
        reason,
    };
    let st = SafeTensors::deserialize(bytes).map_err(|e| bad(e.to_string()))?;
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| bad(e.to_string()))?;
    let mut tensors = HashMap::new();
    for (name, view) in st.tensors() {
        let dtype = match view.dtype() {
            Dtype::F32 => DType::F32,
            Dtype::F16 => DType::F16,
            Dtype::BF16 => DType::BF16,
            other => {
                return Err(Error::WrongDtype {
                    path: path.into(),
                    name,
                    expected: "F32 (or F16, BF16)".into(),
                    found: format!("{other:?}"),
                })
            }
        };
        let t = Tensor::from_raw_buffer(view.data(), dtype, view.shape(), &Device::Cpu)?;
        tensors.insert(name, t);
    }
    let metadata = meta
        .metadata()
        .clone()
        .unwrap_or_default()
        .into_iter()
        .collect();
    Ok((tensors, metadata))
}

/// The config from the metadata, else from the caller's preset, and the two must agree.
fn resolve_config(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
    metadata: &BTreeMap<String, String>,
    options: &LoadOptions,
) -> Result<Config> {
    let meta_error = |key: &str, reason: String| Error::Metadata {
        path: path.into(),
        key: key.into(),
        reason,
    };
    let config = if let Some(json) = metadata.get(CONFIG_KEY) {
        let c: Config = serde_json::from_str(json)
            .map_err(|e| meta_error(CONFIG_KEY, format!("not a valid config: {e}")))?;
        c.validate()
            .map_err(|e| meta_error(CONFIG_KEY, e.to_string()))?;
        c
    } else {
        let preset = match (metadata.get(PRESET_KEY), options.preset) {
            (Some(p), _) => p
                .parse()
                .map_err(|e: Error| meta_error(PRESET_KEY, e.to_string()))?,
            (None, Some(p)) => p,
            (None, None) => {
                return Err(meta_error(
                    PRESET_KEY,
                    "the file does not say which preset it is for; give it \
                     (--preset highd|ngsim|argoverse|iargoverse)"
                        .into(),
                ))
            }
        };
        let variant = match (metadata.get(VARIANT_KEY), options.variant) {
            (Some(v), _) => v
                .parse()
                .map_err(|e: Error| meta_error(VARIANT_KEY, e.to_string()))?,
            (None, Some(v)) => v,
            (None, None) if tensors.contains_key("MultiScaleFus.W_Q.weight") => Variant::Mtft,
            (None, None) => {
                return Err(meta_error(
                    VARIANT_KEY,
                    "the file has no MultiScaleFus tensors, so it is not an MTFT model; \
                     give its variant (--variant m-tf|v-tf)"
                        .into(),
                ))
            }
        };
        let mut c = Config::preset(preset).with_variant(variant);
        if let Some(w) = tensors.get("enc_l1.weight") {
            c.hidden = w.dim(0)?;
        }
        c
    };
    for (given, found, key) in [
        (
            options.preset.map(|p| p.to_string()),
            config.preset.to_string(),
            PRESET_KEY,
        ),
        (
            options.variant.map(|v| v.to_string()),
            config.variant.to_string(),
            VARIANT_KEY,
        ),
    ] {
        if let Some(given) = given.filter(|g| *g != found) {
            return Err(meta_error(
                key,
                format!("the file is a {found} model, but {given} was asked for"),
            ));
        }
    }
    Ok(config)
}

/// Strict check: every tensor of `config` present with its shape; nothing else but
/// the unused `enc_l5`.
pub fn check(path: &Path, tensors: &HashMap<String, Tensor>, config: &Config) -> Result<()> {
    let expected = config.tensor_shapes();
    for (name, shape) in &expected {
        match tensors.get(name) {
            None if UNUSED.contains(&name.as_str()) => {}
            None => {
                return Err(Error::MissingTensor {
                    path: path.into(),
                    name: name.clone(),
                    expected: shape.clone(),
                })
            }
            Some(t) if t.dims() != shape.as_slice() => {
                return Err(Error::WrongShape {
                    path: path.into(),
                    name: name.clone(),
                    expected: shape.clone(),
                    found: t.dims().to_vec(),
                })
            }
            Some(_) => {}
        }
    }
    let mut unexpected: Vec<_> = tensors
        .iter()
        .filter(|(name, _)| !expected.iter().any(|(e, _)| e == *name))
        .collect();
    unexpected.sort_by(|a, b| a.0.cmp(b.0));
    if let Some((name, t)) = unexpected.first() {
        return Err(Error::UnexpectedTensor {
            path: path.into(),
            name: (*name).clone(),
            found: t.dims().to_vec(),
            variant: config.variant.to_string(),
        });
    }
    Ok(())
}

/// Writes the model's tensors (in checkpoint key order) with the config and `extra`
/// metadata, whole or not at all.
pub fn save(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
    config: &Config,
    extra: &BTreeMap<String, String>,
    storage: Storage,
) -> Result<()> {
    save_networks(path, &[(tensors, config, extra)], storage)
}

/// Writes several networks to one file, an ensemble whose forecasts are averaged: the
/// first as [`save`] writes it, each other under its [`member_prefix`], with its config
/// and its `extra` metadata there too. They must share the first's preset, L and T.
pub fn save_networks(
    path: &Path,
    networks: &[(&HashMap<String, Tensor>, &Config, &BTreeMap<String, String>)],
    storage: Storage,
) -> Result<()> {
    let Some(&(_, first, _)) = networks.first() else {
        return Err(Error::Input("no network to save".into()));
    };
    if networks.len() > MAX_NETWORKS {
        return Err(Error::Input(format!(
            "{} networks in one file; at most {MAX_NETWORKS}",
            networks.len()
        )));
    }
    let mut raw = Vec::new();
    let mut metadata = BTreeMap::new();
    for (k, &(tensors, config, extra)) in networks.iter().enumerate() {
        let prefix = member_prefix(k);
        fits(first, config).map_err(|e| Error::Input(format!("network {k}: {e}")))?;
        check(path, tensors, config).map_err(|e| prefixed(e, &prefix))?;
        raw.extend(
            raw_tensors(tensors, config, storage)?
                .into_iter()
                .map(|(name, dtype, shape, data)| (format!("{prefix}{name}"), dtype, shape, data)),
        );
        for (key, value) in extra {
            metadata.insert(format!("{prefix}{key}"), value.clone());
        }
        metadata.insert(
            format!("{prefix}{CONFIG_KEY}"),
            serde_json::to_string(config).map_err(|e| Error::Config(e.to_string()))?,
        );
    }
    metadata.insert(PRESET_KEY.into(), first.preset.to_string());
    metadata.insert(VARIANT_KEY.into(), first.variant.to_string());
    if networks.len() > 1 {
        metadata.insert(MEMBERS_KEY.into(), (networks.len() - 1).to_string());
    }
    write_tensors(path, raw, &metadata)
}

/// One network's tensors as stored: name, dtype, shape and bytes, in checkpoint order.
type RawTensor = (String, Dtype, Vec<usize>, Vec<u8>);

fn raw_tensors(
    tensors: &HashMap<String, Tensor>,
    config: &Config,
    storage: Storage,
) -> Result<Vec<RawTensor>> {
    let mut raw = Vec::new();
    for (name, shape) in config.tensor_shapes() {
        let Some(t) = tensors.get(&name) else {
            continue;
        };
        // The history skip's standardisation is data statistics, not weights: f16 would
        // move each standardised input by up to 1e-3 of its mean over its deviation.
        let statistic = name.starts_with("dec_skip.input_");
        let (dtype, data) = if storage == Storage::F16 && !statistic {
            (
                Dtype::F16,
                t.to_dtype(DType::F16)?
                    .flatten_all()?
                    .to_vec1::<half::f16>()?
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
            )
        } else {
            (
                Dtype::F32,
                to_f32(t)?
                    .flatten_all()?
                    .to_vec1::<f32>()?
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
            )
        };
        raw.push((name, dtype, shape, data));
    }
    Ok(raw)
}

/// Fresh weights as PyTorch initialises the released model, from a seed: Linear
/// weights and biases uniform in +-1/sqrt(fan_in), LSTM cell tensors uniform in
/// +-1/sqrt(D), layer norms weight 1 and bias 0. One SplitMix64 stream per tensor.
pub fn init(config: &Config, seed: u64) -> Result<HashMap<String, Tensor>> {
    let shapes = config.tensor_shapes();
    let mut out = HashMap::with_capacity(shapes.len());
    for (name, shape) in &shapes {
        let count: usize = shape.iter().product();
        let values: Vec<f32> = if name.contains("layer_norm") {
            vec![if name.ends_with(".weight") { 1.0 } else { 0.0 }; count]
        } else if let Some(stat) = name.strip_prefix("dec_skip.input_") {
            // Until the training data's statistics are set: inputs as they are.
            vec![if stat == "std" { 1.0 } else { 0.0 }; count]
        } else {
            let fan_in = if name.starts_with("dec_LT.") {
                config.hidden
            } else {
                let weight = name.replace(".bias", ".weight");
                shapes
                    .iter()
                    .find(|(n, _)| *n == weight)
                    .map_or(1, |(_, s)| s[1])
            };
            let bound = 1.0 / (fan_in as f64).sqrt();
            let mut rng = crate::rng::SplitMix64::named(seed, name);
            (0..count)
                .map(|_| ((2.0 * rng.next_unit() - 1.0) * bound) as f32)
                .collect()
        };
        out.insert(
            name.clone(),
            Tensor::from_vec(values, shape.as_slice(), &Device::Cpu)?,
        );
    }
    Ok(out)
}
