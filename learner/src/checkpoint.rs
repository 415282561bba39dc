//! Checkpoints: one [safetensors](https://github.com/huggingface/safetensors) file per save,
//! holding everything a learner needs to continue exactly where it stopped.
//!
//! **Tensors** (all `F32`, little-endian, shaped as in [`ModelDims::tensors`]):
//! * the policy and critic, under their layout names (`actor.l1.weight`, …, `critic.value.bias`;
//!   vectors are `[1, n]` as in the layout), so the file opens in any safetensors reader;
//! * Adam's first and second moments of each, `adam.moment_1.<name>` and `adam.moment_2.<name>`
//!   (zeros for a tensor Adam has not stepped yet).
//!
//! **`__metadata__`** (string → string, numbers in Rust's round-trip notation, structured values
//! as JSON): `format` (`sitecrew-checkpoint`), `format_version`, `schema_version` (the bus's),
//! `dims.obs|state|hidden|choices|drive`, `layout_hash`, `policy_version`, `adam.beta_1`,
//! `adam.beta_2`, `adam.steps` (JSON: steps per tensor), `value_norm.beta|running_mean|
//! running_mean_sq|debias`, `rng.scheme` and `rng.seed` (the minibatch shuffles, see
//! [`crate::ppo::RNG_SCHEME`]), `counters` (JSON [`Counters`]: updates, samples, chunk accounting,
//! the sequence numbers seen per actor), `ppo_config` (JSON [`PpoConfig`]) and `writer`.
//!
//! **Reading validates everything** before anything is used ([`read`]): the header, the format
//! and its version, every metadata key (no key missing, none unknown), the schema version (this
//! build's: the observations' meaning is part of it), the layout hash, every
//! tensor's presence, dtype and shape, no unknown tensor, finite values everywhere and
//! non-negative second moments. An error names the file and the offending key or tensor; a
//! truncated or corrupt file never loads in part.
//!
//! **Writing is atomic** ([`write()`], [`save_in`]): the bytes go to a temporary file beside the
//! target, are synced, and renamed over it, so a reader sees the old file or the new one. Every
//! encoded file is decoded again before it is written and must give back exactly what was saved.
//!
//! **Files of a run directory**: `checkpoint-NNNNNN.safetensors` (NNNNNN = policy version) and
//! `latest.safetensors`, the newest, both written by [`save_in`]; [`latest_in`] finds the one to
//! resume from and [`read_meta`] tells its version and counters.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::ModuleOptimizer;
use burn::tensor::Tensor;
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};
use sitecrew_ipc_schema::{ModelDims, TENSOR_NAMES};

use crate::LearnerError;
use crate::device::DeviceChoice;
use crate::gather::Accounting;
pub use crate::gather::SeqEntry;
use crate::model::Policy;
use crate::ppo::{ADAM_BETA_1, ADAM_BETA_2, LossHead, Ppo, PpoConfig, RNG_SCHEME, ValueNorm};

/// The `format` metadata value.
pub const FORMAT: &str = "sitecrew-checkpoint";
/// The `format_version` this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// The newest checkpoint of a run directory.
pub const LATEST: &str = "latest.safetensors";
/// Prefix of the first-moment tensors.
pub const MOMENT_1: &str = "adam.moment_1";
/// Prefix of the second-moment tensors.
pub const MOMENT_2: &str = "adam.moment_2";

/// Every metadata key a checkpoint has, no more.
const KEYS: [&str; 25] = [
    "format",
    "format_version",
    "schema_version",
    "dims.obs",
    "dims.state",
    "dims.hidden",
    "dims.choices",
    "dims.drive",
    "layout_hash",
    "policy_version",
    "adam.beta_1",
    "adam.beta_2",
    "adam.steps",
    "value_norm.beta",
    "value_norm.running_mean",
    "value_norm.running_mean_sq",
    "value_norm.debias",
    "rng.scheme",
    "rng.seed",
    "counters",
    "ppo_config",
    "writer",
    // Informational copies for readers of the file: `n_tensors`, `n_floats`, `layout`.
    "n_tensors",
    "n_floats",
    "layout",
];

/// The name of the checkpoint of policy version `version`: `checkpoint-NNNNNN.safetensors`.
pub fn file_name(version: u64) -> String {
    format!("checkpoint-{version:06}.safetensors")
}

/// The learner process's counters, saved so that a resumed learner continues them. All integers:
/// they travel as JSON, whose float parsing (serde_json's default) is not guaranteed to give back
/// the same `f64`.
///
/// Chunk accounting continues from [`Counters::chunks`]. A chunk used before the checkpoint cannot
/// be counted again: actors never resend a chunk, and [`Counters::seqs`] restores every actor's
/// place in its sequence, so the resumed learner would see a resent one as a duplicate. Chunks the
/// old learner received after its last checkpoint are gone with it; the resumed learner counts
/// them as `lost_with_learner` (the gap before the actor's next chunk) when that chunk arrives.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Counters {
    /// PPO updates done (over every life of the learner).
    pub updates: u64,
    /// Robot-steps consumed by those updates.
    pub samples: u64,
    /// Learner wall time so far, milliseconds.
    pub elapsed_ms: u64,
    /// Episodes reported by the actors.
    pub episodes: u64,
    /// Chunk accounting when the checkpoint was written.
    pub chunks: Accounting,
    /// Chunks received but not yet used when the checkpoint was written (waiting for the next
    /// update): a learner resumed from it never sees them and counts them as `unused_at_stop`.
    pub held_chunks: u64,
    /// Every actor's place in its chunk sequence.
    pub seqs: Vec<SeqEntry>,
}

impl Counters {
    /// The incarnation to give actor `actor` when it is started anew for a run resumed from these
    /// counters: one past the last one seen (0 for an actor never seen). An actor process started
    /// with an incarnation the learner already saw would restart its sequence numbers at 0, and
    /// the resumed learner would take its chunks for duplicates.
    pub fn next_incarnation(&self, actor: u32) -> u32 {
        self.seqs.iter().find(|s| s.actor == actor).map_or(0, |s| s.incarnation.saturating_add(1))
    }
}

/// What a checkpoint says besides its tensors.
#[derive(Debug, Clone, PartialEq)]
pub struct Meta {
    /// [`FORMAT_VERSION`] of the file.
    pub format_version: u32,
    /// The shared-memory schema version of the learner that wrote it.
    pub schema_version: u32,
    /// Network shapes.
    pub dims: ModelDims,
    /// Policy version (updates) the weights belong to.
    pub policy_version: u64,
    /// The PPO configuration.
    pub config: PpoConfig,
    /// Value-normalization statistics.
    pub value_norm: ValueNorm,
    /// Seed of the minibatch shuffles ([`RNG_SCHEME`]).
    pub rng_seed: u64,
    /// The learner process's counters.
    pub counters: Counters,
}

impl Meta {
    /// [`ModelDims::layout_hash`] of its dims.
    pub fn layout_hash(&self) -> u64 {
        self.dims.layout_hash()
    }
}

/// A whole checkpoint in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    /// Scalars and counters.
    pub meta: Meta,
    /// The weights message (every tensor of [`ModelDims::tensors`], flat, in order).
    pub weights: Vec<f32>,
    /// Adam's moments and step counts.
    pub adam: AdamState,
}

/// The differences between a checkpoint's dims and the wanted ones, one `"obs: 48 in the
/// checkpoint, 50 wanted"` per field; empty when they match.
pub fn dims_mismatches(checkpoint: &ModelDims, wanted: &ModelDims) -> Vec<String> {
    let pairs = [
        ("obs", checkpoint.obs, wanted.obs),
        ("state", checkpoint.state, wanted.state),
        ("hidden", checkpoint.hidden, wanted.hidden),
        ("choices", checkpoint.choices, wanted.choices),
        ("drive", checkpoint.drive, wanted.drive),
    ];
    pairs
        .iter()
        .filter(|(_, c, w)| c != w)
        .map(|(name, c, w)| format!("{name}: {c} in the checkpoint, {w} wanted"))
        .collect()
}

/// Refuses a checkpoint whose dims differ from `wanted`, naming every differing field.
pub fn check_dims(path: &Path, meta: &Meta, wanted: &ModelDims) -> Result<(), LearnerError> {
    let diff = dims_mismatches(&meta.dims, wanted);
    if diff.is_empty() { Ok(()) } else { Err(fail(path, format!("its networks do not match: {}", diff.join("; ")))) }
}

fn fail(path: &Path, what: impl Into<String>) -> LearnerError {
    LearnerError::Checkpoint { path: path.to_path_buf(), what: what.into() }
}

fn io(path: &Path, e: std::io::Error) -> LearnerError {
    LearnerError::Io { path: path.to_path_buf(), message: e.to_string() }
}

// ------------------------------------------------------------------------------------------------
// Reading
// ------------------------------------------------------------------------------------------------

/// The largest checkpoint file read: weights and both Adam moments of the largest model the
/// config allows (`hidden` ≤ 4096) are well under it.
pub const MAX_FILE_BYTES: u64 = 1 << 30;

/// Reads and validates a checkpoint file (see the module documentation for what is checked).
pub fn read(path: &Path) -> Result<Checkpoint, LearnerError> {
    let size = std::fs::metadata(path).map_err(|e| io(path, e))?.len();
    if size > MAX_FILE_BYTES {
        return Err(fail(path, format!("{size} bytes, more than a checkpoint can be ({MAX_FILE_BYTES})")));
    }
    let bytes = std::fs::read(path).map_err(|e| io(path, e))?;
    decode(&bytes).map_err(|what| fail(path, what))
}

/// The metadata of a checkpoint file: its version, dims, config and counters. The whole file is
/// validated as by [`read`] (checkpoints are small), so a `Meta` is never that of a broken file.
pub fn read_meta(path: &Path) -> Result<Meta, LearnerError> {
    read(path).map(|c| c.meta)
}

/// The checkpoints of a run directory, `(policy version, path)` by version (not
/// `latest.safetensors`).
pub fn list_in(run_dir: &Path) -> Result<Vec<(u64, PathBuf)>, LearnerError> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(run_dir).map_err(|e| io(run_dir, e))? {
        let entry = entry.map_err(|e| io(run_dir, e))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        let version = name
            .strip_prefix("checkpoint-")
            .and_then(|r| r.strip_suffix(".safetensors"))
            .and_then(|v| v.parse::<u64>().ok());
        if let Some(v) = version {
            found.push((v, entry.path()));
        }
    }
    found.sort();
    Ok(found)
}

/// The checkpoint to resume a run from: `latest.safetensors` if the run directory has one, else
/// its `checkpoint-NNNNNN.safetensors` of the highest version, else `None`. An unreadable or
/// missing directory is an error naming it.
pub fn latest_in(run_dir: &Path) -> Result<Option<PathBuf>, LearnerError> {
    let list = list_in(run_dir)?;
    let latest = run_dir.join(LATEST);
    if latest.is_file() {
        return Ok(Some(latest));
    }
    Ok(list.last().map(|(_, p)| p.clone()))
}

/// The value of a metadata key.
fn get<'a>(map: &'a HashMap<String, String>, key: &str) -> Result<&'a str, String> {
    map.get(key).map(String::as_str).ok_or_else(|| format!("metadata key `{key}` is missing"))
}

/// A metadata value parsed with [`std::str::FromStr`] (exact for floats written with `{:?}`).
fn parse<T: std::str::FromStr>(map: &HashMap<String, String>, key: &str) -> Result<T, String> {
    let v = get(map, key)?;
    v.trim()
        .parse::<T>()
        .map_err(|_| format!("metadata key `{key}`: `{v}` is not a valid {}", std::any::type_name::<T>()))
}

/// A metadata value holding JSON.
fn parse_json<T: serde::de::DeserializeOwned>(map: &HashMap<String, String>, key: &str) -> Result<T, String> {
    serde_json::from_str(get(map, key)?).map_err(|e| format!("metadata key `{key}`: {e}"))
}

/// A finite f64 metadata value.
fn parse_finite(map: &HashMap<String, String>, key: &str) -> Result<f64, String> {
    let x: f64 = parse(map, key)?;
    if x.is_finite() { Ok(x) } else { Err(format!("metadata key `{key}` is not finite: {x}")) }
}

/// Says whether the bytes are cut short, before the safetensors crate says it less plainly.
fn truncation(bytes: &[u8]) -> Option<String> {
    let len = bytes.len();
    let Some(head) = bytes.first_chunk::<8>() else {
        return Some(format!("truncated: {len} bytes, not even the 8-byte header length"));
    };
    let n = u64::from_le_bytes(*head);
    if n > 100_000_000 {
        return Some(format!("corrupt header: its length field says {n} bytes"));
    }
    let have = (len - 8) as u64;
    if n > have {
        return Some(format!("truncated: the header announces {n} bytes, only {have} follow"));
    }
    // The header is all there: find where the last tensor ends.
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n as usize]).ok()?;
    let end = header
        .as_object()?
        .iter()
        .filter(|(k, _)| *k != "__metadata__")
        .filter_map(|(_, v)| v.get("data_offsets")?.get(1)?.as_u64())
        .max()?;
    let data = have - n;
    (end > data).then(|| format!("truncated: its tensors need {end} bytes of data, the file has {data}"))
}

/// Decodes and validates a checkpoint; the error says what is wrong (without the file name).
fn decode(bytes: &[u8]) -> Result<Checkpoint, String> {
    if let Some(why) = truncation(bytes) {
        return Err(why);
    }
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| format!("corrupt safetensors header: {e}"))?;
    let st = SafeTensors::deserialize(bytes).map_err(|e| format!("corrupt safetensors file: {e}"))?;
    let map = header.metadata().as_ref().ok_or("no `__metadata__`: not a sitecrew checkpoint")?;

    // Format first, so a foreign file gets the plainest message.
    let format = get(map, "format")?;
    if format != FORMAT {
        return Err(format!("metadata key `format` is `{format}`, not `{FORMAT}`: not a sitecrew checkpoint"));
    }
    let format_version: u32 = parse(map, "format_version")?;
    if format_version != FORMAT_VERSION {
        return Err(format!("format version {format_version}; this build reads version {FORMAT_VERSION}"));
    }
    if let Some(key) = map.keys().find(|k| !KEYS.contains(&k.as_str())) {
        return Err(format!("unknown metadata key `{key}`"));
    }
    let schema_version: u32 = parse(map, "schema_version")?;
    let same = sitecrew_ipc_schema::SAME_OBSERVATIONS;
    if !same.contains(&schema_version) {
        return Err(format!(
            "metadata key `schema_version` = {schema_version}; this build reads the observations of schema \
             versions {same:?}: a policy trained on other observations would read this build's wrongly"
        ));
    }

    // Dims and the layout hash.
    let mut d = [0u32; 5];
    for (v, key) in d.iter_mut().zip(["dims.obs", "dims.state", "dims.hidden", "dims.choices", "dims.drive"]) {
        *v = parse(map, key)?;
        if *v == 0 || *v > 1 << 20 {
            return Err(format!("metadata key `{key}` = {v} is out of range"));
        }
    }
    let dims = ModelDims { obs: d[0], state: d[1], hidden: d[2], choices: d[3], drive: d[4] };
    let hash: u64 = parse(map, "layout_hash")?;
    if hash != dims.layout_hash() {
        return Err(format!("metadata key `layout_hash` = {hash} does not match the dims' {}", dims.layout_hash()));
    }
    let policy_version: u64 = parse(map, "policy_version")?;

    // PPO config, value norm, RNG.
    let config: PpoConfig = parse_json(map, "ppo_config")?;
    config.validate().map_err(|e| format!("metadata key `ppo_config`: {e}"))?;
    let value_norm = ValueNorm {
        beta: parse_finite(map, "value_norm.beta")?,
        running_mean: parse_finite(map, "value_norm.running_mean")?,
        running_mean_sq: parse_finite(map, "value_norm.running_mean_sq")?,
        debias: parse_finite(map, "value_norm.debias")?,
    };
    if value_norm.beta != config.value_norm_beta {
        return Err(format!(
            "metadata key `value_norm.beta` = {:?} differs from ppo_config.value_norm_beta = {:?}",
            value_norm.beta, config.value_norm_beta
        ));
    }
    if !(0.0..=1.0).contains(&value_norm.debias) || value_norm.running_mean_sq < 0.0 {
        return Err("metadata keys `value_norm.*`: debias outside [0, 1] or a negative mean square".into());
    }
    let scheme = get(map, "rng.scheme")?;
    if scheme != RNG_SCHEME {
        return Err(format!("metadata key `rng.scheme` is `{scheme}`; this build shuffles with `{RNG_SCHEME}`"));
    }
    let rng_seed: u64 = parse(map, "rng.seed")?;

    // Adam.
    for (key, want) in [("adam.beta_1", ADAM_BETA_1), ("adam.beta_2", ADAM_BETA_2)] {
        let got: f32 = parse(map, key)?;
        if got != want {
            return Err(format!("metadata key `{key}` = {got}; this build's Adam uses {want}"));
        }
    }
    let steps_map: BTreeMap<String, u64> = parse_json(map, "adam.steps")?;
    let mut steps = Vec::with_capacity(TENSOR_NAMES.len());
    for name in TENSOR_NAMES {
        steps.push(*steps_map.get(name).ok_or_else(|| format!("metadata key `adam.steps` has no entry `{name}`"))?);
    }
    if let Some(extra) = steps_map.keys().find(|k| !TENSOR_NAMES.contains(&k.as_str())) {
        return Err(format!("metadata key `adam.steps` has an unknown entry `{extra}`"));
    }

    // Counters.
    let counters: Counters = parse_json(map, "counters")?;
    if let Some(s) = counters.seqs.iter().find(|s| s.next == 0) {
        return Err(format!("metadata key `counters`: actor {} has next sequence number 0", s.actor));
    }

    // Tensors: exactly the expected ones, F32, layout shapes, finite. The dims are the file's
    // word until the tensors are checked, so nothing is allocated for them beyond what the file
    // itself holds.
    let specs = dims.tensors();
    let n = dims.total_len();
    let needed = (n as u128) * 3 * 4;
    if needed > bytes.len() as u128 {
        return Err(format!(
            "the dims (obs {}, state {}, hidden {}, choices {}, drive {}) need {needed} bytes of tensors; the file has {}",
            dims.obs,
            dims.state,
            dims.hidden,
            dims.choices,
            dims.drive,
            bytes.len()
        ));
    }
    let mut expected: Vec<String> = Vec::with_capacity(3 * specs.len());
    for prefix in ["", MOMENT_1, MOMENT_2] {
        for spec in &specs {
            expected.push(if prefix.is_empty() { spec.name.to_string() } else { format!("{prefix}.{}", spec.name) });
        }
    }
    if let Some(extra) = st.names().into_iter().find(|name| !expected.iter().any(|e| e == name)) {
        return Err(format!("unknown tensor `{extra}`"));
    }
    let mut flat = [vec![0.0f32; n], vec![0.0f32; n], vec![0.0f32; n]];
    for (k, name) in expected.iter().enumerate() {
        let (which, spec) = (k / specs.len(), specs[k % specs.len()]);
        let view = st.tensor(name).map_err(|_| format!("tensor `{name}` is missing"))?;
        if view.dtype() != Dtype::F32 {
            return Err(format!("tensor `{name}` has dtype {:?}, expected F32", view.dtype()));
        }
        if view.shape() != spec.shape {
            return Err(format!(
                "tensor `{name}` has shape {:?}, expected {:?} (dims obs {}, state {}, hidden {}, choices {}, drive {})",
                view.shape(),
                spec.shape,
                dims.obs,
                dims.state,
                dims.hidden,
                dims.choices,
                dims.drive
            ));
        }
        let dst = &mut flat[which][spec.range()];
        for (i, (x, b)) in dst.iter_mut().zip(view.data().chunks_exact(4)).enumerate() {
            *x = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            if !x.is_finite() {
                return Err(format!("tensor `{name}` element {i} is {x}"));
            }
            if which == 2 && *x < 0.0 {
                return Err(format!("tensor `{name}` element {i} is negative ({x}): not a second moment"));
            }
        }
        if which > 0 && steps[k % specs.len()] == 0 && dst.iter().any(|&x| x != 0.0) {
            return Err(format!("tensor `{name}` is not zero although `adam.steps` says 0 for it"));
        }
    }
    let [weights, moment_1, moment_2] = flat;
    Ok(Checkpoint {
        meta: Meta { format_version, schema_version, dims, policy_version, config, value_norm, rng_seed, counters },
        weights,
        adam: AdamState { moment_1, moment_2, steps },
    })
}

// ------------------------------------------------------------------------------------------------
// Writing
// ------------------------------------------------------------------------------------------------

/// The metadata map of a checkpoint.
fn metadata(ck: &Checkpoint) -> Result<HashMap<String, String>, String> {
    let m = &ck.meta;
    let steps: BTreeMap<&str, u64> = TENSOR_NAMES.iter().copied().zip(ck.adam.steps.iter().copied()).collect();
    let layout: Vec<String> = m.dims.tensors().iter().map(|t| format!("{}{:?}", t.name, t.shape)).collect();
    let vn = &m.value_norm;
    let entries: Vec<(&str, String)> = vec![
        ("format", FORMAT.into()),
        ("format_version", FORMAT_VERSION.to_string()),
        ("schema_version", m.schema_version.to_string()),
        ("dims.obs", m.dims.obs.to_string()),
        ("dims.state", m.dims.state.to_string()),
        ("dims.hidden", m.dims.hidden.to_string()),
        ("dims.choices", m.dims.choices.to_string()),
        ("dims.drive", m.dims.drive.to_string()),
        ("layout_hash", m.dims.layout_hash().to_string()),
        ("policy_version", m.policy_version.to_string()),
        ("adam.beta_1", format!("{ADAM_BETA_1:?}")),
        ("adam.beta_2", format!("{ADAM_BETA_2:?}")),
        ("adam.steps", to_json("adam.steps", &steps)?),
        ("value_norm.beta", format!("{:?}", vn.beta)),
        ("value_norm.running_mean", format!("{:?}", vn.running_mean)),
        ("value_norm.running_mean_sq", format!("{:?}", vn.running_mean_sq)),
        ("value_norm.debias", format!("{:?}", vn.debias)),
        ("rng.scheme", RNG_SCHEME.into()),
        ("rng.seed", m.rng_seed.to_string()),
        ("counters", to_json("counters", &m.counters)?),
        ("ppo_config", to_json("ppo_config", &m.config)?),
        ("writer", format!("sitecrew-learner {}", env!("CARGO_PKG_VERSION"))),
        ("n_tensors", (3 * TENSOR_NAMES.len()).to_string()),
        ("n_floats", m.dims.total_len().to_string()),
        ("layout", layout.join(" ")),
    ];
    Ok(entries.into_iter().map(|(k, v)| (k.to_string(), v)).collect())
}

/// A metadata value that is a structure, as JSON.
fn to_json<T: Serialize>(key: &str, v: &T) -> Result<String, String> {
    serde_json::to_string(v).map_err(|e| format!("metadata key `{key}`: {e}"))
}

/// Whether two float slices are bitwise equal.
fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// The bytes of a checkpoint file. They are decoded again here and must give back `ck` exactly
/// (so every file written can be read, and read as it was meant): non-finite weights or moments,
/// or lengths that do not fit the dims, are refused.
pub fn encode(ck: &Checkpoint) -> Result<Vec<u8>, LearnerError> {
    let here = Path::new("(being written)");
    let n = ck.meta.dims.total_len();
    for (what, len) in
        [("weights", ck.weights.len()), (MOMENT_1, ck.adam.moment_1.len()), (MOMENT_2, ck.adam.moment_2.len())]
    {
        if len != n {
            return Err(fail(here, format!("{what} has {len} floats, the dims need {n}")));
        }
    }
    if ck.adam.steps.len() != TENSOR_NAMES.len() {
        return Err(fail(
            here,
            format!("adam.steps has {} entries, expected {}", ck.adam.steps.len(), TENSOR_NAMES.len()),
        ));
    }
    let specs = ck.meta.dims.tensors();
    let mut buffers: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::with_capacity(3 * specs.len());
    for (prefix, src) in [("", &ck.weights), (MOMENT_1, &ck.adam.moment_1), (MOMENT_2, &ck.adam.moment_2)] {
        for spec in &specs {
            let name = if prefix.is_empty() { spec.name.to_string() } else { format!("{prefix}.{}", spec.name) };
            let bytes: Vec<u8> = src[spec.range()].iter().flat_map(|x| x.to_le_bytes()).collect();
            buffers.push((name, spec.shape.to_vec(), bytes));
        }
    }
    let mut views = Vec::with_capacity(buffers.len());
    for (name, shape, bytes) in &buffers {
        let view = TensorView::new(Dtype::F32, shape.clone(), bytes).map_err(|e| fail(here, format!("{name}: {e}")))?;
        views.push((name.as_str(), view));
    }
    let meta = metadata(ck).map_err(|e| fail(here, e))?;
    let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| fail(here, e.to_string()))?;
    let back = decode(&bytes).map_err(|e| fail(here, format!("would not read back: {e}")))?;
    let (a, b) = (&back.meta, &ck.meta);
    let vn = |v: &ValueNorm| [v.beta, v.running_mean, v.running_mean_sq, v.debias].map(f64::to_bits);
    let parts = [
        ("ppo_config", a.config == b.config),
        ("counters", a.counters == b.counters),
        ("value_norm", vn(&a.value_norm) == vn(&b.value_norm)),
        (
            "scalars",
            (a.dims, a.policy_version, a.rng_seed, a.schema_version)
                == (b.dims, b.policy_version, b.rng_seed, b.schema_version),
        ),
        ("weights", same_bits(&back.weights, &ck.weights)),
        ("adam", back.adam.bitwise_eq(&ck.adam)),
    ];
    if let Some((what, _)) = parts.iter().find(|(_, same)| !same) {
        return Err(fail(here, format!("`{what}` would not read back exactly from its text form")));
    }
    Ok(bytes)
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, synced, renamed over it.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), LearnerError> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let result = std::fs::File::create(&tmp)
        .and_then(|mut f| f.write_all(bytes).and_then(|_| f.sync_all()))
        .and_then(|_| std::fs::rename(&tmp, path));
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(io(path, e));
    }
    // Make the rename itself durable where the platform allows it.
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Writes a checkpoint file atomically (see [`encode`]).
pub fn write(path: &Path, ck: &Checkpoint) -> Result<(), LearnerError> {
    let bytes = encode(ck).map_err(|e| match e {
        LearnerError::Checkpoint { what, .. } => fail(path, what),
        other => other,
    })?;
    write_atomic(path, &bytes)
}

/// Writes `checkpoint-NNNNNN.safetensors` (NNNNNN = its policy version) and `latest.safetensors`
/// in `run_dir`, each atomically; returns the first one's path.
pub fn save_in(run_dir: &Path, ck: &Checkpoint) -> Result<PathBuf, LearnerError> {
    let path = run_dir.join(file_name(ck.meta.policy_version));
    let bytes = encode(ck).map_err(|e| match e {
        LearnerError::Checkpoint { what, .. } => fail(&path, what),
        other => other,
    })?;
    write_atomic(&path, &bytes)?;
    write_atomic(&run_dir.join(LATEST), &bytes)?;
    Ok(path)
}
// ------------------------------------------------------------------------------------------------
// The learner's state ↔ a checkpoint: exact resume
// ------------------------------------------------------------------------------------------------

/// Adam's per-parameter state, in the order of [`ModelDims::tensors`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct AdamState {
    /// First moments, flat like a weights message.
    pub moment_1: Vec<f32>,
    /// Second moments, flat like a weights message.
    pub moment_2: Vec<f32>,
    /// Adam steps taken per tensor, in [`sitecrew_ipc_schema::TENSOR_NAMES`] order (0: no state
    /// yet; its moments are then zero).
    pub steps: Vec<u64>,
}

impl AdamState {
    /// No state: what Adam holds before its first step.
    pub fn empty(dims: &ModelDims) -> Self {
        let n = dims.total_len();
        Self { moment_1: vec![0.0; n], moment_2: vec![0.0; n], steps: vec![0; dims.tensors().len()] }
    }

    /// Whether every moment and step count is bitwise equal (`==` on floats would call
    /// `-0.0 == 0.0` equal).
    pub fn bitwise_eq(&self, other: &Self) -> bool {
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        self.steps == other.steps
            && bits(&self.moment_1) == bits(&other.moment_1)
            && bits(&self.moment_2) == bits(&other.moment_2)
    }
}

/// Each parameter's dotted name, [`burn::module::ParamId`] and rank, in visit order.
struct ParamIds {
    path: Vec<String>,
    out: Vec<(String, u64, usize)>,
}

impl ModuleVisitor for ParamIds {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.out.push((self.path.join("."), param.id.val(), D));
    }
}

/// The `(name, id, rank)` of every parameter of `policy`, checked against the layout order.
fn param_ids(policy: &Policy) -> Result<Vec<(String, u64, usize)>, LearnerError> {
    let mut v = ParamIds { path: Vec::new(), out: Vec::new() };
    policy.visit(&mut v);
    let names: Vec<&str> = v.out.iter().map(|(n, _, _)| n.as_str()).collect();
    if names != TENSOR_NAMES {
        return Err(LearnerError::Layout(format!("parameters {names:?} are not the layout's {TENSOR_NAMES:?}")));
    }
    Ok(v.out)
}

/// Field names of burn 0.22's `AdamState` in its optimizer record (`{param id}.{field}`).
const ADAM_MOMENTS: [&str; 2] = ["momentum.moment_1", "momentum.moment_2"];
/// The step count's scalar.
const ADAM_TIME: &str = "momentum.time";
/// The rank scalar burn's `ModuleOptimizer` adds per parameter.
const ADAM_RANK: &str = "__rank";

fn pack_err(e: impl std::fmt::Debug) -> LearnerError {
    LearnerError::Backend(format!("optimizer record: {e:?}"))
}

impl Ppo {
    /// Adam's first and second moments and step counts, per tensor of the layout, read out of
    /// burn's optimizer record. Refuses a record with an entry it does not know (a burn whose
    /// `AdamState` changed) rather than dropping it.
    pub fn adam_state(&self) -> Result<AdamState, LearnerError> {
        let ids = param_ids(&self.policy)?;
        let specs = self.dims.tensors();
        let index: HashMap<u64, usize> = ids.iter().enumerate().map(|(k, (_, id, _))| (*id, k)).collect();
        let mut state = AdamState::empty(&self.dims);
        let mut seen = vec![[false; 2]; specs.len()];
        let reader = burn_pack::Reader::from_bytes(self.optim.into_bytes().map_err(pack_err)?).map_err(pack_err)?;
        let scalars = reader.scalars().clone();
        for tensor in reader.into_tensors().map_err(pack_err)? {
            let (name, dtype, _shape, param_id, bytes) = tensor.into_parts().map_err(pack_err)?;
            let bad = |what: &str| LearnerError::Layout(format!("Adam state `{name}`: {what}"));
            let k = *param_id.and_then(|id| index.get(&id)).ok_or_else(|| bad("not a parameter of the policy"))?;
            let field = name.split_once('.').map(|(_, f)| f).unwrap_or("");
            let which = ADAM_MOMENTS.iter().position(|m| *m == field).ok_or_else(|| bad("unknown field"))?;
            let spec = specs[k];
            if dtype != burn_pack::DType::F32 || bytes.len() != spec.len() * 4 {
                return Err(bad(&format!("{dtype:?} of {} bytes, expected F32 × {}", bytes.len(), spec.len())));
            }
            let dst = if which == 0 { &mut state.moment_1 } else { &mut state.moment_2 };
            for (d, b) in dst[spec.range()].iter_mut().zip(bytes.chunks_exact(4)) {
                *d = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            }
            seen[k][which] = true;
        }
        for (key, value) in &scalars {
            let bad = |what: &str| LearnerError::Layout(format!("Adam scalar `{key}`: {what}"));
            let (id, field) = key.split_once('.').ok_or_else(|| bad("no parameter id"))?;
            let k = *id.parse::<u64>().ok().and_then(|id| index.get(&id)).ok_or_else(|| bad("not a parameter"))?;
            match field {
                ADAM_TIME => state.steps[k] = u64::try_from(*value).map_err(|_| bad("not a step count"))?,
                ADAM_RANK => {
                    if usize::try_from(*value).ok() != Some(ids[k].2) {
                        return Err(bad(&format!("rank {value:?}, the parameter has {}", ids[k].2)));
                    }
                }
                _ => return Err(bad("unknown field")),
            }
        }
        for (k, spec) in specs.iter().enumerate() {
            if (state.steps[k] > 0) != (seen[k] == [true, true]) {
                return Err(LearnerError::Layout(format!(
                    "Adam state of `{}`: {} steps with moments {:?}",
                    spec.name, state.steps[k], seen[k]
                )));
            }
        }
        Ok(state)
    }

    /// An Adam holding `adam` for the parameters of `policy`, through burn's optimizer record
    /// (the same path [`ModuleOptimizer::from_bytes`] takes for its own files).
    fn adam_from_state(config: &PpoConfig, policy: &Policy, adam: &AdamState) -> Result<ModuleOptimizer, LearnerError> {
        let ids = param_ids(policy)?;
        let specs = policy.dims().tensors();
        let optim = Ppo::adam(config);
        if adam.steps.iter().all(|&s| s == 0) {
            return Ok(optim);
        }
        let (mut tensors, mut scalars) = (Vec::new(), Vec::new());
        for (k, (_, id, rank)) in ids.iter().enumerate() {
            if adam.steps[k] == 0 {
                continue;
            }
            let spec = specs[k];
            let shape: Vec<usize> = if *rank == 1 { vec![spec.len()] } else { spec.shape.to_vec() };
            for (field, src) in ADAM_MOMENTS.iter().zip([&adam.moment_1, &adam.moment_2]) {
                let bytes: Vec<u8> = src[spec.range()].iter().flat_map(|x| x.to_le_bytes()).collect();
                tensors.push(burn_pack::Tensor::new(
                    format!("{id}.{field}"),
                    burn_pack::DType::F32,
                    shape.clone(),
                    Some(*id),
                    burn_pack::Bytes::from_bytes_vec(bytes),
                ));
            }
            let steps = usize::try_from(adam.steps[k]).map_err(|_| LearnerError::State("Adam step count".into()))?;
            scalars.push((format!("{id}.{ADAM_TIME}"), burn_pack::Scalar::from(steps)));
            scalars.push((format!("{id}.{ADAM_RANK}"), burn_pack::Scalar::from(*rank)));
        }
        let mut writer = burn_pack::Writer::new(tensors);
        for (key, value) in scalars {
            writer = writer.with_scalar(&key, value);
        }
        optim.from_bytes(writer.into_bytes().map_err(pack_err)?).map_err(pack_err)
    }

    /// Everything needed to continue exactly, as a [`Checkpoint`]: weights, Adam moments and step
    /// counts, value-norm statistics, version, seed and config, with the caller's `counters`.
    pub fn to_checkpoint(&self, counters: Counters) -> Result<Checkpoint, LearnerError> {
        Ok(Checkpoint {
            meta: Meta {
                format_version: FORMAT_VERSION,
                schema_version: sitecrew_ipc_schema::SCHEMA_VERSION,
                dims: self.dims,
                policy_version: self.version,
                config: self.config.clone(),
                value_norm: self.value_norm.clone(),
                rng_seed: self.seed,
                counters,
            },
            weights: self.weights(),
            adam: self.adam_state()?,
        })
    }

    /// The learner a [`Checkpoint`] holds, continuing bit for bit where it was saved (the
    /// checkpoint is validated by [`read`]; this checks the lengths again and
    /// that burn took every Adam moment back).
    pub fn from_checkpoint(ckpt: &Checkpoint) -> Result<Self, LearnerError> {
        Self::from_checkpoint_on(ckpt, DeviceChoice::Cpu)
    }

    /// [`Ppo::from_checkpoint`] on `device`: a checkpoint holds host arrays only, so one saved on
    /// any device continues on any other.
    pub fn from_checkpoint_on(ckpt: &Checkpoint, device: DeviceChoice) -> Result<Self, LearnerError> {
        let meta = &ckpt.meta;
        meta.config.validate()?;
        let dims = meta.dims;
        let n = dims.total_len();
        for (field, got) in [
            ("weights", ckpt.weights.len()),
            ("adam.moment_1", ckpt.adam.moment_1.len()),
            ("adam.moment_2", ckpt.adam.moment_2.len()),
        ] {
            if got != n {
                return Err(LearnerError::Shape { field, expected: n, got });
            }
        }
        if ckpt.adam.steps.len() != TENSOR_NAMES.len() {
            return Err(LearnerError::Shape {
                field: "adam.steps",
                expected: TENSOR_NAMES.len(),
                got: ckpt.adam.steps.len(),
            });
        }
        let loss_head = LossHead::for_device(device);
        let device = crate::device::open(device)?;
        let policy = Policy::new(&dims, 0, &device).load_flat(&ckpt.weights)?;
        let optim = Self::adam_from_state(&meta.config, &policy, &ckpt.adam)?;
        let ppo = Self {
            config: meta.config.clone(),
            dims,
            device,
            policy,
            optim,
            value_norm: meta.value_norm.clone(),
            version: meta.policy_version,
            seed: meta.rng_seed,
            budget_left: 1.0,
            loss_head,
        };
        if !ppo.adam_state()?.bitwise_eq(&ckpt.adam) {
            return Err(LearnerError::State("burn's Adam did not take the checkpoint's moments back exactly".into()));
        }
        Ok(ppo)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::synthetic_batch;

    #[test]
    fn checkpoint_round_trip_keeps_adam_and_the_moments_matter() {
        let dims = ModelDims { obs: 6, state: 7, hidden: 16, choices: 4, drive: 2 };
        let config = PpoConfig { epochs: 2, minibatches: 2, ..PpoConfig::default() };
        let mut a = Ppo::new(dims, config.clone(), 11).unwrap();
        // Before any update Adam holds nothing, and the round trip keeps it so.
        let empty = a.to_checkpoint(Counters::default()).unwrap();
        assert!(empty.adam.bitwise_eq(&AdamState::empty(&dims)));
        assert!(Ppo::from_checkpoint(&empty).unwrap().adam_state().unwrap().bitwise_eq(&empty.adam));
        let mut b1 = synthetic_batch(&dims, 4, 16, 1);
        a.update(&b1).unwrap();
        let saved = a.to_checkpoint(Counters::default()).unwrap();
        assert_eq!(saved.adam.steps, vec![4; 15], "2 epochs × 2 minibatches");
        assert!(saved.adam.moment_2.iter().all(|&v| v >= 0.0) && saved.adam.moment_1.iter().any(|&m| m != 0.0));
        let b = Ppo::from_checkpoint(&saved).unwrap();
        assert_eq!((a.weights(), a.version(), a.value_norm()), (b.weights(), b.version(), b.value_norm()));
        assert!(b.adam_state().unwrap().bitwise_eq(&saved.adam));
        // A learner with the same weights, value norm and version but no Adam history lands
        // elsewhere after one more update: the moments matter.
        b1.version.iter_mut().for_each(|v| *v = 1);
        let mut resumed = Ppo::from_checkpoint(&saved).unwrap();
        let no_history = Checkpoint { adam: AdamState::empty(&dims), ..saved.clone() };
        let mut fresh = Ppo::from_checkpoint(&no_history).unwrap();
        resumed.update(&b1).unwrap();
        fresh.update(&b1).unwrap();
        assert_ne!(resumed.weights(), fresh.weights());
        // Lengths that do not fit the dims are refused, not panicked on.
        let mut short = saved.clone();
        short.adam.moment_1.pop();
        let err = Ppo::from_checkpoint(&short).err().expect("refused").to_string();
        assert!(err.contains("adam.moment_1"), "{err}");
    }
}
