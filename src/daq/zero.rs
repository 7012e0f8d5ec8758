//! `msmd --zero-output`: put the configured output at 0 A with the least it needs
//! (docs/service.md, "The safety net").
//!
//! It runs as the unit's `ExecStopPost`, after the daemon ended in whatever way — a
//! watchdog kill, a crash, a refused start — so it must work exactly when the rest
//! does not: the config is read leniently (only the keys that locate the output; an
//! unknown key, a bad range or a wrong type elsewhere is reported and ignored), the
//! input side (ADC, scales, name) is never read, and the device is claimed first so
//! that a refused second daemon never zeroes the output of the one that owns it.

use std::path::{Path, PathBuf};

use super::{claim, DaqError};
use crate::config::{Backend, Config, IioConfig, SerialConfig};

/// Why the output could not be located from the config.
#[derive(Debug, thiserror::Error)]
pub enum LocateError {
    #[error("the config is not TOML, so the output cannot be located: {0}")]
    NotToml(toml::de::Error),
    #[error("daq.backend = {0} is not one of mock, iio, serial: the output cannot be located")]
    Backend(toml::Value),
    #[error("cannot read config {}: {error}", path.display())]
    Read {
        path: PathBuf,
        error: std::io::Error,
    },
}

/// What the safety net did.
#[derive(Debug, PartialEq, Eq)]
pub enum ZeroOutcome {
    /// The output was written to 0 A: the sentence says what was written where.
    Zeroed(String),
    /// Nothing to do (the mock backend has no hardware).
    NothingToDo(String),
    /// Another process (a running msmd) owns the device: its output is left alone.
    OwnedElsewhere(String),
}

/// The keys that locate the output, each from the config or its default, and what
/// was wrong with the config if anything (reported, not fatal).
#[derive(Debug, Clone, PartialEq)]
pub struct OutputTarget {
    pub backend: Backend,
    pub iio_device: PathBuf,
    pub iio_channel: String,
    pub serial_port: PathBuf,
    pub serial_baud: u32,
    pub serial_current_offset: f64,
    /// Problems found while reading the config leniently (one sentence each).
    pub warnings: Vec<String>,
}

impl OutputTarget {
    /// From a parsed and validated config.
    pub fn from_config(cfg: &Config) -> Self {
        Self {
            backend: cfg.daq.backend,
            iio_device: cfg.daq.iio.device.clone(),
            iio_channel: cfg.daq.iio.current_channel.clone(),
            serial_port: cfg.daq.serial.port.clone(),
            serial_baud: cfg.daq.serial.baud,
            serial_current_offset: cfg.daq.serial.current_offset,
            warnings: Vec::new(),
        }
    }

    /// From config text that may be invalid: the strict parse is tried first (its
    /// error becomes a warning); then only `daq.backend`, `daq.iio.device`,
    /// `daq.iio.current_channel`, `daq.serial.port`, `daq.serial.baud` and
    /// `daq.serial.current_offset` are looked up, each falling back to its default.
    /// Fails only when the text is not TOML at all or `daq.backend` is unusable.
    pub fn from_toml_lenient(text: &str) -> Result<Self, LocateError> {
        let mut warnings = Vec::new();
        match Config::from_toml(text) {
            Ok(cfg) => return Ok(Self::from_config(&cfg)),
            Err(e) => warnings.push(format!(
                "the config is not valid ({e}); using only the keys that locate the output"
            )),
        }
        let table: toml::Table = text.parse().map_err(LocateError::NotToml)?;
        let get = |path: &[&str]| -> Option<&toml::Value> {
            let mut v = table.get(path[0])?;
            for k in &path[1..] {
                v = v.get(k)?;
            }
            Some(v)
        };
        let backend = match get(&["daq", "backend"]) {
            None => Backend::Mock,
            Some(v) => match v.as_str() {
                Some("mock") => Backend::Mock,
                Some("iio") => Backend::Iio,
                Some("serial") => Backend::Serial,
                _ => return Err(LocateError::Backend(v.clone())),
            },
        };
        let iio = IioConfig::default();
        let serial = SerialConfig::default();
        let mut text_key = |path: &[&str], default: String| -> String {
            match get(path) {
                None => default,
                Some(v) => v.as_str().map(str::to_string).unwrap_or_else(|| {
                    warnings.push(format!(
                        "{} = {v} is not text; using {default:?}",
                        path.join(".")
                    ));
                    default
                }),
            }
        };
        let iio_device = PathBuf::from(text_key(
            &["daq", "iio", "device"],
            iio.device.display().to_string(),
        ));
        let iio_channel = text_key(&["daq", "iio", "current_channel"], iio.current_channel);
        let serial_port = PathBuf::from(text_key(
            &["daq", "serial", "port"],
            serial.port.display().to_string(),
        ));
        let serial_baud = match get(&["daq", "serial", "baud"]) {
            None => serial.baud,
            Some(v) => match v
                .as_integer()
                .and_then(|b| u32::try_from(b).ok())
                .filter(|&b| b > 0)
            {
                Some(b) => b,
                None => {
                    warnings.push(format!(
                        "daq.serial.baud = {v} is not a baud rate; using {}",
                        serial.baud
                    ));
                    serial.baud
                }
            },
        };
        let serial_current_offset = match get(&["daq", "serial", "current_offset"]) {
            None => serial.current_offset,
            Some(v) => match v
                .as_float()
                .or_else(|| v.as_integer().map(|i| i as f64))
                .filter(|x| x.is_finite())
            {
                Some(x) => x,
                None => {
                    warnings.push(format!(
                        "daq.serial.current_offset = {v} is not a number; using 0"
                    ));
                    0.0
                }
            },
        };
        Ok(Self {
            backend,
            iio_device,
            iio_channel,
            serial_port,
            serial_baud,
            serial_current_offset,
            warnings,
        })
    }

    /// From the file at `path` (or the defaults when there is none).
    pub fn from_file_lenient(path: Option<&Path>) -> Result<Self, LocateError> {
        match path {
            None => Ok(Self::from_config(&Config::default())),
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|error| LocateError::Read {
                    path: p.to_path_buf(),
                    error,
                })?;
                Self::from_toml_lenient(&text)
            }
        }
    }
}

/// Put the output of `target` at 0 A.
pub fn zero_output(target: &OutputTarget) -> Result<ZeroOutcome, DaqError> {
    let result = match target.backend {
        Backend::Mock => {
            return Ok(ZeroOutcome::NothingToDo(
                "mock backend: no hardware output to zero".into(),
            ))
        }
        Backend::Iio => super::iio::zero_output(&target.iio_device, &target.iio_channel),
        Backend::Serial => super::serial::zero_output(
            &target.serial_port,
            target.serial_baud,
            target.serial_current_offset,
        ),
    };
    match result {
        Ok(done) => Ok(ZeroOutcome::Zeroed(done)),
        Err(e) if claim::is_held_elsewhere(&e) => Ok(ZeroOutcome::OwnedElsewhere(e.0)),
        Err(e) => Err(e),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unknown_key_elsewhere_still_locates_the_output() {
        let t = OutputTarget::from_toml_lenient(
            "[daq]\nbackend = \"iio\"\n[daq.iio]\ndevice = \"/tmp/x\"\ncurrent_channel = \"voltage1\"\n[control]\nbogus = 1\n",
        )
        .unwrap();
        assert_eq!(t.backend, Backend::Iio);
        assert_eq!(t.iio_device, PathBuf::from("/tmp/x"));
        assert_eq!(t.iio_channel, "voltage1");
        assert_eq!(t.warnings.len(), 1, "{:?}", t.warnings);
        assert!(t.warnings[0].contains("bogus"), "{:?}", t.warnings);
    }

    #[test]
    fn a_config_that_is_not_toml_or_names_no_backend_is_an_error() {
        assert!(OutputTarget::from_toml_lenient("[daq\n").is_err());
        let e = OutputTarget::from_toml_lenient("[daq]\nbackend = \"usb\"\n").unwrap_err();
        assert!(matches!(e, LocateError::Backend(_)), "{e}");
        assert!(e.to_string().contains("daq.backend"), "{e}");
    }

    #[test]
    fn wrong_types_fall_back_to_the_default_with_a_warning() {
        let t = OutputTarget::from_toml_lenient(
            "[daq]\nbackend = \"serial\"\n[daq.serial]\nport = 7\nbaud = -1\n",
        )
        .unwrap();
        assert_eq!(t.serial_port, SerialConfig::default().port);
        assert_eq!(t.serial_baud, SerialConfig::default().baud);
        assert!(t.warnings.iter().any(|w| w.contains("daq.serial.port")));
        assert!(t.warnings.iter().any(|w| w.contains("daq.serial.baud")));
    }
}
