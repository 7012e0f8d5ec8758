//! The controller's hysteresis model as a value: the KP operators of `[model]` and the DC
//! gain κ (docs/control.md §2, §3), the part of the model the daemon swaps live
//! (docs/protocol.md, `model`). The plant keys (`plant_b0`, `plant_a1`, `plant_a0`,
//! `delay_s`) are not part of it: they shape the mock rig, the simulator and the
//! margins, and change only with a restart.
//!
//! One validation serves the config's `[model]`, a `[model] file` and a socket `load`,
//! each refusal naming its key (`model.alpha[2]`).

use super::kp::{KpHysteresis, KpOperator};
use crate::config::ModelConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Most KP operators a model may have: the feedforward evaluates every operator a few
/// times per cycle (docs/control.md §3), so the count bounds the cycle time.
pub const MODEL_OPERATORS_MAX: usize = 1024;

/// The hysteresis keys of `[model]`, in the order they are written.
pub const HYSTERESIS_KEYS: [&str; 5] = ["dc_gain", "alpha", "beta", "gamma", "m"];

/// The plant keys of `[model]`: not swapped live.
pub const PLANT_KEYS: [&str; 4] = ["plant_b0", "plant_a1", "plant_a0", "delay_s"];

/// The KP hysteresis and κ: the swappable part of `[model]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HysteresisModel {
    /// κ, m/A: the feedforward's target is y*_H = x*/κ.
    pub dc_gain: f64,
    /// Rising zero crossings α_n, A.
    pub alpha: Vec<f64>,
    /// Falling zero crossings β_n, A.
    pub beta: Vec<f64>,
    /// Slopes (weights) γ_n.
    pub gamma: Vec<f64>,
    /// Saturations m_n.
    pub m: Vec<f64>,
}

/// What kind of refusal: the shape of the model, or a value outside its range.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelErrorKind {
    /// Missing, unknown or mistyped keys, unequal lengths, non-finite numbers.
    Invalid,
    /// A number outside its range (α < β, γ < 0, m ≤ 0, κ ≤ 0, too many operators).
    OutOfRange,
}

/// A model refused, naming the key (`model.alpha[2]`) and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{key}`: {reason}")]
pub struct ModelError {
    pub kind: ModelErrorKind,
    /// The dotted key, `model.` included.
    pub key: String,
    pub reason: String,
}

impl ModelError {
    fn invalid(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            kind: ModelErrorKind::Invalid,
            key: key.into(),
            reason: reason.into(),
        }
    }

    fn range(key: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            kind: ModelErrorKind::OutOfRange,
            key: key.into(),
            reason: reason.into(),
        }
    }
}

/// A model file that cannot be used, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum ModelFileError {
    #[error("cannot read model file {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("model file {path}: {error}")]
    Model { path: String, error: ModelError },
}

impl ModelFileError {
    /// The key at fault (`model.file` when the file itself cannot be read).
    pub fn key(&self) -> &str {
        match self {
            ModelFileError::Read { .. } => "model.file",
            ModelFileError::Model { error, .. } => &error.key,
        }
    }
}

impl HysteresisModel {
    /// The hysteresis part of `[model]`.
    pub fn from_config(m: &ModelConfig) -> Self {
        Self {
            dc_gain: m.dc_gain,
            alpha: m.alpha.clone(),
            beta: m.beta.clone(),
            gamma: m.gamma.clone(),
            m: m.m.clone(),
        }
    }

    /// Write this model into `m`'s hysteresis keys (the plant keys stay).
    pub fn apply_to(&self, m: &mut ModelConfig) {
        m.dc_gain = self.dc_gain;
        m.alpha = self.alpha.clone();
        m.beta = self.beta.clone();
        m.gamma = self.gamma.clone();
        m.m = self.m.clone();
    }

    /// Operators in the model.
    pub fn operators(&self) -> usize {
        self.alpha.len()
    }

    /// The KP model, every operator retracted. Call on a validated model.
    pub fn kp(&self) -> KpHysteresis {
        let ops = (0..self.alpha.len())
            .map(|i| {
                KpOperator::from_crossings(self.alpha[i], self.beta[i], self.gamma[i], self.m[i])
            })
            .collect();
        KpHysteresis::new(ops)
    }

    /// The ranges of docs/config.md `[model]`: κ > 0; 1 ..= [`MODEL_OPERATORS_MAX`]
    /// operators, `beta`, `gamma` and `m` as long as `alpha`; every number finite,
    /// α_n ≥ β_n, γ_n ≥ 0, m_n > 0. The first violation, naming its key.
    pub fn validate(&self) -> Result<(), ModelError> {
        let finite = |key: &str, v: f64| {
            if v.is_finite() {
                Ok(())
            } else {
                Err(ModelError::invalid(
                    key,
                    format!("{v} is not a finite number"),
                ))
            }
        };
        finite("model.dc_gain", self.dc_gain)?;
        if self.dc_gain <= 0.0 {
            return Err(ModelError::range(
                "model.dc_gain",
                format!("{} must be positive", self.dc_gain),
            ));
        }
        let n = self.alpha.len();
        if n == 0 {
            return Err(ModelError::invalid(
                "model.alpha",
                "needs at least one operator",
            ));
        }
        if n > MODEL_OPERATORS_MAX {
            return Err(ModelError::range(
                "model.alpha",
                format!(
                    "{n} operators are more than {MODEL_OPERATORS_MAX} (the feedforward \
                     evaluates every operator a few times per cycle)"
                ),
            ));
        }
        for (key, v) in [
            ("model.beta", &self.beta),
            ("model.gamma", &self.gamma),
            ("model.m", &self.m),
        ] {
            if v.len() != n {
                return Err(ModelError::invalid(
                    key,
                    format!("has {} entries but model.alpha has {n}", v.len()),
                ));
            }
        }
        for i in 0..n {
            finite(&format!("model.alpha[{i}]"), self.alpha[i])?;
            finite(&format!("model.beta[{i}]"), self.beta[i])?;
            finite(&format!("model.gamma[{i}]"), self.gamma[i])?;
            finite(&format!("model.m[{i}]"), self.m[i])?;
            if self.gamma[i] < 0.0 {
                return Err(ModelError::range(
                    format!("model.gamma[{i}]"),
                    format!("{} must not be negative", self.gamma[i]),
                ));
            }
            if self.m[i] <= 0.0 {
                return Err(ModelError::range(
                    format!("model.m[{i}]"),
                    format!("{} must be positive", self.m[i]),
                ));
            }
            if self.alpha[i] < self.beta[i] {
                return Err(ModelError::range(
                    format!("model.alpha[{i}]"),
                    format!("α = {} must be ≥ β = {}", self.alpha[i], self.beta[i]),
                ));
            }
        }
        Ok(())
    }

    /// A model from JSON (the socket's `"model":{...}`): every key present, none other,
    /// then [`Self::validate`]. A plant key is refused: the plant is not swapped live.
    pub fn from_json(v: &serde_json::Value) -> Result<Self, ModelError> {
        let Some(obj) = v.as_object() else {
            return Err(ModelError::invalid(
                "model",
                "must be an object {dc_gain, alpha, beta, gamma, m}",
            ));
        };
        check_keys(&obj.keys().map(|k| k.as_str()).collect::<Vec<_>>())?;
        let model: HysteresisModel = serde_path_to_error::deserialize(v).map_err(|e| {
            let path = e.path().to_string();
            let key = if path == "." || path.is_empty() {
                "model".to_string()
            } else {
                format!("model.{path}")
            };
            ModelError::invalid(key, e.into_inner().to_string())
        })?;
        model.validate()?;
        Ok(model)
    }

    /// The model as a `[model]` TOML table: the text `msmctl model show --toml` prints
    /// and a `[model] file` holds.
    pub fn to_toml_table(&self) -> String {
        #[derive(Serialize)]
        struct Doc<'a> {
            model: &'a HysteresisModel,
        }
        toml::to_string(&Doc { model: self }).expect("a model serializes")
    }

    /// A model from TOML text holding a `[model]` table with the hysteresis keys (as
    /// [`Self::to_toml_table`] writes), then [`Self::validate`].
    pub fn from_toml(text: &str) -> Result<Self, ModelError> {
        let doc: toml::Table =
            toml::from_str(text).map_err(|e| ModelError::invalid("model", e.to_string()))?;
        for key in doc.keys() {
            if key != "model" {
                return Err(ModelError::invalid(
                    key.clone(),
                    "a model file holds one `[model]` table and nothing else",
                ));
            }
        }
        let Some(toml::Value::Table(table)) = doc.get("model") else {
            return Err(ModelError::invalid("model", "no `[model]` table"));
        };
        check_keys(&table.keys().map(|k| k.as_str()).collect::<Vec<_>>())?;
        let model: HysteresisModel =
            serde_path_to_error::deserialize(toml::Value::Table(table.clone())).map_err(|e| {
                ModelError::invalid(format!("model.{}", e.path()), e.into_inner().to_string())
            })?;
        model.validate()?;
        Ok(model)
    }

    /// [`Self::from_toml`] on a file; errors name the file.
    pub fn load(path: &Path) -> Result<Self, ModelFileError> {
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ModelFileError::Read {
            path: shown.clone(),
            source,
        })?;
        Self::from_toml(&text).map_err(|error| ModelFileError::Model { path: shown, error })
    }
}

/// The message for a plant key offered where only the hysteresis model is swapped.
pub const PLANT_NOT_SWAPPED: &str = "the plant is not swapped live; restart with it in the config";

/// Every hysteresis key present, no plant key and nothing unknown.
fn check_keys(keys: &[&str]) -> Result<(), ModelError> {
    for &k in keys {
        if PLANT_KEYS.contains(&k) {
            return Err(ModelError::invalid(format!("model.{k}"), PLANT_NOT_SWAPPED));
        }
        if !HYSTERESIS_KEYS.contains(&k) {
            return Err(ModelError::invalid(
                format!("model.{k}"),
                format!("unknown key (a model has {})", HYSTERESIS_KEYS.join(", ")),
            ));
        }
    }
    for want in HYSTERESIS_KEYS {
        if !keys.contains(&want) {
            return Err(ModelError::invalid(format!("model.{want}"), "is missing"));
        }
    }
    Ok(())
}

/// Where the model in force came from (docs/mcap.md `/msm/model`, docs/protocol.md
/// `model`). A new source is one variant here and its name in [`Self::ALL`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelSource {
    /// The config's inline `[model]` keys (or their defaults).
    Config,
    /// `[model] file`.
    File,
    /// A socket `load`.
    Socket,
    /// A socket `revert`: the model the daemon started with.
    Revert,
    /// An online adaptation's weight set (docs/control.md §9).
    Adapt,
}

impl ModelSource {
    pub const ALL: [ModelSource; 5] = [
        ModelSource::Config,
        ModelSource::File,
        ModelSource::Socket,
        ModelSource::Revert,
        ModelSource::Adapt,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            ModelSource::Config => "config",
            ModelSource::File => "file",
            ModelSource::Socket => "socket",
            ModelSource::Revert => "revert",
            ModelSource::Adapt => "adapt",
        }
    }

    pub fn parse(s: &str) -> Option<ModelSource> {
        Self::ALL.iter().copied().find(|m| m.as_str() == s)
    }

    /// A small code for the loop's wait-free event (docs/mcap.md `/msm/event`).
    pub fn code(self) -> u8 {
        Self::ALL.iter().position(|&m| m == self).unwrap_or(0) as u8
    }

    pub fn from_code(code: u8) -> Option<ModelSource> {
        Self::ALL.get(code as usize).copied()
    }
}

impl std::fmt::Display for ModelSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One model that ran: from cycle `seq` on, the `change`-th swap (0 = the start's),
/// from `source` (a `/msm/model` message, docs/mcap.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelRecord {
    /// The first cycle it ran.
    pub seq: u64,
    /// Swaps before it since the start (0 for the model the daemon started with).
    pub change: u64,
    pub source: ModelSource,
    pub model: HysteresisModel,
}

/// The models of a run, for whoever reports or logs them (the socket server, the
/// recorder): the one the daemon started with and those sent to the loop since, by
/// swap number. The loop itself never touches it; [`ModelBook::ran`] drops the
/// records older than the newest that ran.
#[derive(Debug)]
pub struct ModelBook {
    inner: std::sync::Mutex<BookInner>,
}

#[derive(Debug)]
struct BookInner {
    start: ModelRecord,
    /// Swaps sent, by number; `seq` is `u64::MAX` until the loop ran it.
    sent: std::collections::BTreeMap<u64, ModelRecord>,
    next_change: u64,
}

impl ModelBook {
    /// The book of a run that starts with `model` from `source`, at cycle 0.
    pub fn new(model: HysteresisModel, source: ModelSource) -> Self {
        Self {
            inner: std::sync::Mutex::new(BookInner {
                start: ModelRecord {
                    seq: 0,
                    change: 0,
                    source,
                    model,
                },
                sent: Default::default(),
                next_change: 1,
            }),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BookInner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The model the daemon started with.
    pub fn start(&self) -> ModelRecord {
        self.lock().start.clone()
    }

    /// Note a model about to be sent; returns its swap number.
    pub fn register(&self, model: HysteresisModel, source: ModelSource) -> u64 {
        let mut b = self.lock();
        let change = b.next_change;
        b.next_change += 1;
        b.sent.insert(
            change,
            ModelRecord {
                seq: u64::MAX,
                change,
                source,
                model,
            },
        );
        change
    }

    /// A registered model that was not sent after all.
    pub fn forget(&self, change: u64) {
        self.lock().sent.remove(&change);
    }

    /// Swap `change` (0: the start's), as far as known.
    pub fn get(&self, change: u64) -> Option<ModelRecord> {
        let b = self.lock();
        if change == 0 {
            return Some(b.start.clone());
        }
        b.sent.get(&change).cloned()
    }

    /// Swap `change` ran from cycle `seq` on: its record, with the seq, and the records
    /// before it dropped (the loop will never run them: the newest sent wins).
    pub fn ran(&self, change: u64, seq: u64) -> Option<ModelRecord> {
        let mut b = self.lock();
        if change == 0 {
            return Some(b.start.clone());
        }
        let r = b.sent.get_mut(&change)?;
        r.seq = seq;
        let r = r.clone();
        b.sent = b.sent.split_off(&change);
        Some(r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn seed() -> HysteresisModel {
        HysteresisModel::from_config(&ModelConfig::default())
    }

    #[test]
    fn the_default_model_is_valid_and_round_trips_through_toml_and_json() {
        let m = seed();
        m.validate().unwrap();
        let text = m.to_toml_table();
        assert!(text.starts_with("[model]"), "{text}");
        assert_eq!(HysteresisModel::from_toml(&text).unwrap(), m);
        let v = serde_json::to_value(&m).unwrap();
        assert_eq!(HysteresisModel::from_json(&v).unwrap(), m);
        assert_eq!(m.kp(), KpHysteresis::from_config(&ModelConfig::default()));
    }

    #[test]
    fn bad_models_are_refused_naming_the_key() {
        let ok = serde_json::to_value(seed()).unwrap();
        let with = |key: &str, v: serde_json::Value| {
            let mut o = ok.clone();
            o[key] = v;
            HysteresisModel::from_json(&o).unwrap_err()
        };
        let cases = [
            (
                with("dc_gain", json!(0.0)),
                "model.dc_gain",
                ModelErrorKind::OutOfRange,
            ),
            (
                with("beta", json!([0.8, 1.4])),
                "model.beta",
                ModelErrorKind::Invalid,
            ),
            (
                with("gamma", json!([1.0, -1.0, 1.0])),
                "model.gamma[1]",
                ModelErrorKind::OutOfRange,
            ),
            (
                with("m", json!([0.7, 0.7, 0.0])),
                "model.m[2]",
                ModelErrorKind::OutOfRange,
            ),
            (
                with("alpha", json!([1.8, 1.0, 3.4])),
                "model.alpha[1]",
                ModelErrorKind::OutOfRange,
            ),
            (
                with("alpha", json!([])),
                "model.alpha",
                ModelErrorKind::Invalid,
            ),
            (
                with("alpha", json!("1.8")),
                "model.alpha",
                ModelErrorKind::Invalid,
            ),
            (
                with("delay_s", json!(0.002)),
                "model.delay_s",
                ModelErrorKind::Invalid,
            ),
            (
                with("speed", json!(1)),
                "model.speed",
                ModelErrorKind::Invalid,
            ),
        ];
        for (e, key, kind) in cases {
            assert_eq!(e.key, key, "{e}");
            assert_eq!(e.kind, kind, "{e}");
        }
        let e = with("plant_b0", json!(1.0));
        assert!(e.reason.contains("not swapped live"), "{e}");
        let mut missing = ok.clone();
        missing.as_object_mut().unwrap().remove("m");
        assert_eq!(
            HysteresisModel::from_json(&missing).unwrap_err().key,
            "model.m"
        );
        let n = MODEL_OPERATORS_MAX + 1;
        let big = HysteresisModel {
            dc_gain: 1e-4,
            alpha: vec![2.0; n],
            beta: vec![1.0; n],
            gamma: vec![1.0; n],
            m: vec![0.5; n],
        };
        assert_eq!(big.validate().unwrap_err().kind, ModelErrorKind::OutOfRange);
    }

    #[test]
    fn a_model_file_holds_one_model_table() {
        let e = HysteresisModel::from_toml("[model]\ndc_gain = 1e-4\n").unwrap_err();
        assert_eq!(e.key, "model.alpha");
        let e = HysteresisModel::from_toml(&format!(
            "{}\n[loop]\nrate_hz = 1\n",
            seed().to_toml_table()
        ))
        .unwrap_err();
        assert_eq!(e.key, "loop");
        let e = HysteresisModel::from_toml("[control]\n").unwrap_err();
        assert_eq!(e.key, "control");
        let e = HysteresisModel::from_toml("x = ").unwrap_err();
        assert_eq!(e.key, "model");
    }

    #[test]
    fn the_book_keeps_what_may_still_run() {
        let book = ModelBook::new(seed(), ModelSource::File);
        assert_eq!(book.start().source, ModelSource::File);
        let mut other = seed();
        other.dc_gain = 9e-5;
        let a = book.register(other.clone(), ModelSource::Socket);
        let b = book.register(seed(), ModelSource::Adapt);
        let c = book.register(seed(), ModelSource::Socket);
        book.forget(c);
        assert_eq!((a, b, c), (1, 2, 3));
        assert_eq!(book.get(a).unwrap().model, other);
        assert!(book.get(c).is_none());
        let r = book.ran(b, 500).unwrap();
        assert_eq!((r.seq, r.change, r.source), (500, 2, ModelSource::Adapt));
        assert!(book.get(a).is_none(), "skipped: it never ran");
        assert_eq!(book.get(b).unwrap().seq, 500);
        assert_eq!(book.get(0).unwrap().change, 0);
        assert_eq!(book.register(seed(), ModelSource::Revert), 4);
    }

    #[test]
    fn sources_have_names_and_codes() {
        for s in ModelSource::ALL {
            assert_eq!(ModelSource::parse(s.as_str()), Some(s));
            assert_eq!(ModelSource::from_code(s.code()), Some(s));
            assert_eq!(serde_json::to_value(s).unwrap(), json!(s.as_str()));
        }
    }
}
