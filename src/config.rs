//! The TOML configuration of docs/config.md.
//!
//! Every key is optional and defaults to the built-in value (which equals
//! `config/msmd.toml`); unknown keys, wrong types and out-of-range values are
//! refused with the key's dotted name and the reason.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

use crate::control::Mode;

/// The default config file looked up when `--config` is not given.
pub const SYSTEM_CONFIG: &str = "/etc/msmd/msmd.toml";

/// Largest current the amplifier may ever be commanded (docs/control.md §4), A.
pub const CURRENT_LIMIT_A: f64 = 5.0;

/// Default `control.kp_max`, A/m. With `control.ki_max` and `control.ki_over_kp_max`
/// it bounds the gains to a region that keeps the default loop stable at the default
/// model's steepest KP slope (g = 3.47): its worst point, (kp_max, ki_max), has a
/// 2.3 dB gain margin and a 9.6° phase margin there (`msmctl margins`); the seed's
/// gains (1.13e4, 3.06e5) and `msmctl tune`'s default proposal (1.36e4, 5.21e5) are
/// inside. See docs/config-limits.md.
pub const KP_MAX_DEFAULT: f64 = 2.0e4;
/// Default `control.ki_max`, A/(m·s); see [`KP_MAX_DEFAULT`].
pub const KI_MAX_DEFAULT: f64 = 5.5e5;
/// Default `control.ki_over_kp_max`, 1/s: without it a nearly pure integral
/// controller (kp ≈ 0, ki ≥ 3e5) would be unstable at the steepest slope; the seed's
/// ratio is 27 1/s, `msmctl tune`'s default 38 1/s.
pub const KI_OVER_KP_MAX_DEFAULT: f64 = 100.0;
/// Default `control.slew_a_per_s`, A/s: a full 0 → 5 A swing takes 5 ms (10 cycles
/// at 2 kHz), 0.5 A per cycle, never the whole range in one cycle.
pub const SLEW_A_PER_S_DEFAULT: f64 = 1000.0;

/// Default `control.max_trajectory_points`: 100 000 points, 1.6 MB of upload.
pub const MAX_TRAJECTORY_POINTS_DEFAULT: usize = 100_000;

/// Highest `control.max_trajectory_points` accepted (16 MB of upload a connection).
pub const MAX_TRAJECTORY_POINTS_LIMIT: usize = 1_000_000;
/// Default `control.max_reference_hz`, Hz: a tenth of the Nyquist rate at 2 kHz,
/// below the plant's resonance (117 Hz).
pub const MAX_REFERENCE_HZ_DEFAULT: f64 = 100.0;
/// Largest `daq.serial.timeout_ms`, ms.
pub const SERIAL_TIMEOUT_MAX_MS: f64 = 1000.0;
/// Largest `loop.queue_samples`: 2^24 samples (1 GiB of 64-byte samples, locked).
pub const QUEUE_SAMPLES_MAX: usize = 1 << 24;
/// Longest `socket.path` in bytes: `sun_path` holds 108 bytes with the final NUL.
pub const SOCKET_PATH_MAX_BYTES: usize = 107;
/// Largest `log.rotate_mb`, MiB (16 GiB).
pub const ROTATE_MB_MAX: f64 = 16384.0;
/// Largest `log.flush_ms`, ms (a crash loses at most a minute).
pub const FLUSH_MS_MAX: u64 = 60_000;
/// Largest `daq.serial.baud`.
pub const BAUD_MAX: u32 = 12_000_000;
/// `loop.cpu` must be below this (`CPU_SETSIZE`, the affinity mask's size).
pub const CPU_SETSIZE: usize = 1024;
/// Largest `model.delay_s`, s.
pub const DELAY_MAX_S: f64 = 1.0;
/// `control.ff_gain` times the period, K·Ts, is at most this.
pub const FF_GAIN_TS_MAX: f64 = 10.0;
/// Largest `control.ff_lead_s`, s: ten times the seed plant's delay.
pub const FF_LEAD_MAX_S: f64 = 0.05;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("config: {0}")]
    Syntax(String),
    #[error("config key `{key}`: {reason}")]
    Invalid { key: String, reason: String },
}

fn invalid(key: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key: key.to_string(),
        reason: reason.into(),
    }
}

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    #[serde(rename = "loop")]
    pub loop_: LoopConfig,
    pub control: ControlConfig,
    pub model: ModelConfig,
    pub daq: DaqConfig,
    pub socket: SocketConfig,
    pub log: LogConfig,
    pub learn: LearnConfig,
    pub adapt: AdaptConfig,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoopConfig {
    /// Control rate, Hz.
    pub rate_hz: f64,
    /// SCHED_FIFO priority of the control thread (1..=99).
    pub priority: i32,
    /// CPU to pin the control thread to; absent = no pinning.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cpu: Option<usize>,
    /// Refuse to start without SCHED_FIFO and mlockall instead of warning.
    pub require_realtime: bool,
    /// Capacity of the sample queue from the control thread to the recorder, in samples.
    pub queue_samples: usize,
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self {
            rate_hz: 2000.0,
            priority: 80,
            cpu: None,
            require_realtime: false,
            queue_samples: 65536,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControlConfig {
    /// Mode at start: off, current, pi, ff or 2dof.
    pub mode: Mode,
    /// Proportional gain, A/m (docs/control.md §4).
    pub kp: f64,
    /// Integral gain, A/(m·s) (docs/control.md §4).
    pub ki: f64,
    /// Highest `kp` accepted, in the config and by the `gains` command, A/m.
    pub kp_max: f64,
    /// Highest `ki` accepted, in the config and by the `gains` command, A/(m·s).
    pub ki_max: f64,
    /// Highest ratio ki/kp accepted (the PI's zero, the integral corner), 1/s: the
    /// integral action may not dominate the proportional one (`ki ≤ ki_over_kp_max·kp`).
    pub ki_over_kp_max: f64,
    /// Corner of the second-order measurement low-pass F(s), Hz.
    pub filter_hz: f64,
    /// `true`: e = F·x* − F·x; `false` (the seed): e = x* − F·x.
    pub filter_reference: bool,
    /// Integrator gain K of the inversion-free feedforward, 1/s (docs/control.md §3).
    pub ff_gain: f64,
    /// How far ahead of the reference the feedforward aims, s, rounded to whole cycles
    /// (docs/control.md §3, "The lead"); 0: at the reference itself (the seed).
    pub ff_lead_s: f64,
    /// Upper limit of the commanded current, A (at most 5 A).
    pub current_max: f64,
    /// Slew limit of the commanded current, A/s; 0 disables it.
    pub slew_a_per_s: f64,
    /// Highest frequency of a sine, triangle or chirp reference, Hz (below the
    /// Nyquist rate); ramps are bounded by the steepest full-range sine at it.
    pub max_reference_hz: f64,
    /// Lowest position reference accepted, m.
    pub position_min: f64,
    /// Highest position reference accepted, m.
    pub position_max: f64,
    /// Most points a trajectory upload may hold (docs/protocol.md, `trajectory`): bounds
    /// the memory a connection's upload takes, 16 bytes a point.
    pub max_trajectory_points: usize,
    /// Reference in force at start, in the command-line form of docs/cli.md
    /// (`sine:offset=200um,amplitude=150um,frequency=1Hz`); absent = hold.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reference: Option<String>,
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            mode: Mode::Off,
            kp: 1.13e4,
            ki: 3.06e5,
            kp_max: KP_MAX_DEFAULT,
            ki_max: KI_MAX_DEFAULT,
            ki_over_kp_max: KI_OVER_KP_MAX_DEFAULT,
            filter_hz: 10.0,
            filter_reference: true,
            ff_gain: 2000.0,
            ff_lead_s: 0.0,
            current_max: 5.0,
            slew_a_per_s: SLEW_A_PER_S_DEFAULT,
            max_reference_hz: MAX_REFERENCE_HZ_DEFAULT,
            position_min: 0.0,
            position_max: 450e-6,
            max_trajectory_points: MAX_TRAJECTORY_POINTS_DEFAULT,
            reference: None,
        }
    }
}

/// The controller's model: its KP hysteresis (docs/control.md §2) and the plant G(s) (docs/control.md §1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// DC gain κ used by the feedforward, y*_H = x*/κ, m/A.
    pub dc_gain: f64,
    /// Numerator b0 of G(s) = b0·e^(−sT)/(s² + a1·s + a0).
    pub plant_b0: f64,
    pub plant_a1: f64,
    pub plant_a0: f64,
    /// Plant dead time T, s.
    pub delay_s: f64,
    /// Rising zero crossings α_n, A.
    pub alpha: Vec<f64>,
    /// Falling zero crossings β_n, A.
    pub beta: Vec<f64>,
    /// Slopes γ_n.
    pub gamma: Vec<f64>,
    /// Saturations m_n.
    pub m: Vec<f64>,
    /// `[model] file`: a TOML file whose `[model]` table holds the hysteresis keys
    /// (`dc_gain`, `alpha`, `beta`, `gamma`, `m`) instead of this table. Resolved when
    /// the config is read: the keys are filled in from the file, this is cleared and
    /// [`Self::loaded_from`] names the file.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub file: Option<PathBuf>,
    /// The file the hysteresis keys came from, if `file` was given (not a key).
    #[serde(skip)]
    pub loaded_from: Option<PathBuf>,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            dc_gain: 8.378e-5,
            plant_b0: 45.57,
            plant_a1: 737.9,
            plant_a0: 5.439e5,
            delay_s: 0.002,
            alpha: vec![1.8, 2.6, 3.4],
            beta: vec![0.8, 1.4, 2.0],
            gamma: vec![1.0, 1.4, 1.07],
            m: vec![0.72, 0.72, 0.72],
            file: None,
            loaded_from: None,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    Mock,
    Iio,
    Serial,
}

impl Backend {
    pub fn as_str(self) -> &'static str {
        match self {
            Backend::Mock => "mock",
            Backend::Iio => "iio",
            Backend::Serial => "serial",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DaqConfig {
    pub backend: Backend,
    pub mock: MockConfig,
    pub iio: IioConfig,
    pub serial: SerialConfig,
}

impl Default for DaqConfig {
    fn default() -> Self {
        Self {
            backend: Backend::Mock,
            mock: MockConfig::default(),
            iio: IioConfig::default(),
            serial: SerialConfig::default(),
        }
    }
}

/// The mock rig of docs/control.md §5: its own dense KP, gain error, noise and faults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MockConfig {
    /// Seed of the sensor noise and the fault draws.
    pub seed: u64,
    /// Sensor noise standard deviation, m.
    pub noise_m: f64,
    /// Relative gain error of the rig against the controller's model (0.06 = +6 %).
    pub gain_error: f64,
    /// Operators per controller-model operator in the rig's denser KP.
    pub operators_per_branch: usize,
    /// Width of the spread of the rig's thresholds around the model's, A.
    pub spread_a: f64,
    /// Probability per sample that a reading fails (a DAQ fault).
    pub dropout_rate: f64,
    /// Stuck sensor: from this time on (s) the reading freezes; negative = never.
    pub stuck_at_s: f64,
    /// Duration of the stuck sensor, s.
    pub stuck_for_s: f64,
    /// Noise burst: start time, s; negative = never.
    pub burst_at_s: f64,
    /// Duration of the noise burst, s.
    pub burst_for_s: f64,
    /// Noise standard deviation during the burst, m.
    pub burst_noise_m: f64,
    /// Warm-up (docs/control.md §5): the drift below runs linearly from 0 to its full
    /// size over this time, s, then holds; 0 = no warm-up.
    pub warmup_s: f64,
    /// Relative drop of the rig's gain at the end of the warm-up (0.1 = −10 %).
    pub warmup_gain_drop: f64,
    /// Shift of every switching threshold α, β of the rig at the end of the warm-up, A.
    pub warmup_threshold_shift_a: f64,
}

impl Default for MockConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            noise_m: 8e-6,
            gain_error: 0.06,
            operators_per_branch: 12,
            spread_a: 0.5,
            dropout_rate: 0.0,
            stuck_at_s: -1.0,
            stuck_for_s: 0.0,
            burst_at_s: -1.0,
            burst_for_s: 0.0,
            burst_noise_m: 80e-6,
            warmup_s: 0.0,
            warmup_gain_drop: 0.0,
            warmup_threshold_shift_a: 0.0,
        }
    }
}

/// docs/daq.md, IIO.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IioConfig {
    pub device: PathBuf,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    pub position_channel: String,
    pub current_channel: String,
    pub sensor_m_per_mv: f64,
    pub sensor_offset_m: f64,
    pub amplifier_a_per_mv: f64,
}

impl Default for IioConfig {
    fn default() -> Self {
        Self {
            device: PathBuf::from("/sys/bus/iio/devices/iio:device0"),
            name: None,
            position_channel: "voltage0".into(),
            current_channel: "voltage0".into(),
            sensor_m_per_mv: 1.0e-7,
            sensor_offset_m: 0.0,
            amplifier_a_per_mv: 5.0e-4,
        }
    }
}

/// docs/daq.md, Serial protocol.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SerialConfig {
    pub port: PathBuf,
    pub baud: u32,
    /// A sample not received within this time is a timeout, ms.
    pub timeout_ms: f64,
    /// Consecutive timeouts after which the loop goes to its safe state.
    pub safe_after_timeouts: u32,
    /// Share of the last 64 frames lost or damaged (seq gaps, CRC failures, the
    /// device's damaged-command flags) at which the loop goes to its safe state.
    pub max_frame_loss: f64,
    /// Metres per ADC LSB.
    pub position_scale: f64,
    /// ADC offset in LSB added before scaling.
    pub position_offset: f64,
    /// Amperes per DAC LSB.
    pub current_scale: f64,
    /// DAC offset in LSB subtracted after scaling.
    pub current_offset: f64,
}

impl Default for SerialConfig {
    fn default() -> Self {
        Self {
            port: PathBuf::from("/dev/ttyACM0"),
            baud: 2_000_000,
            timeout_ms: 1.5,
            safe_after_timeouts: 3,
            max_frame_loss: 0.25,
            position_scale: 1.0e-8,
            position_offset: 0.0,
            current_scale: 5.0 / 65535.0,
            current_offset: 0.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SocketConfig {
    pub path: PathBuf,
    /// File mode of the socket, octal text.
    pub mode: String,
    /// Group owning the socket; empty = the daemon's group.
    pub group: String,
    /// Members of this group get `status` and `subscribe` only; empty = none.
    pub readonly_group: String,
    /// Accept a `mode` that lets others write (0o002): anyone on the machine could
    /// then move the actuator. Off by default.
    pub allow_world_writable: bool,
}

impl Default for SocketConfig {
    fn default() -> Self {
        Self {
            path: PathBuf::from("/run/msmd/msmd.sock"),
            mode: "0660".into(),
            group: String::new(),
            readonly_group: String::new(),
            allow_world_writable: false,
        }
    }
}

impl SocketConfig {
    /// `socket.mode` parsed as octal permission bits (docs/config.md, `[socket]`): the one
    /// parser the config check and the socket's bind use.
    pub fn mode_bits(&self) -> Result<u32, ConfigError> {
        let txt = self.mode.trim_start_matches("0o");
        match u32::from_str_radix(txt, 8) {
            Ok(m) if m <= 0o777 => Ok(m),
            _ => Err(invalid(
                "socket.mode",
                format!("`{}` is not an octal file mode like \"0660\"", self.mode),
            )),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LogConfig {
    pub dir: PathBuf,
    /// Start a new file when the current one exceeds this size, MiB; 0 disables rotation.
    pub rotate_mb: f64,
    /// Samples reach the file at least this often, ms.
    pub flush_ms: u64,
    /// Start recording when the daemon starts.
    pub record_at_start: bool,
}

impl Default for LogConfig {
    fn default() -> Self {
        Self {
            dir: PathBuf::from("/var/lib/msmd"),
            rotate_mb: 256.0,
            flush_ms: 1000,
            record_at_start: true,
        }
    }
}

/// Largest `learn.max_period_s` × `loop.rate_hz`: the learner's rings hold two
/// periods of three f64 (48 MiB at this bound).
pub const LEARN_PERIOD_SAMPLES_MAX: f64 = 1.0e6;

/// `[learn]`: the learning feedforward for periodic references (docs/control.md §8).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnConfig {
    /// Learn at start (else only after `learn on`).
    pub enabled: bool,
    /// Where the correction acts: "target" (the feedforward's position target) or
    /// "current" (added to the command).
    pub acts_on: crate::control::learn::ActsOn,
    /// Longest period learned, s; the table is allocated for it at start.
    pub max_period_s: f64,
    /// Learning gain γ per period, in (0, 1].
    pub gain: f64,
    /// Phase lead, s; absent = derived from the model at the reference's frequency.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lead_s: Option<f64>,
    /// Width of the zero-phase Q window (centred moving average), s; 0 = no Q.
    pub q_window_s: f64,
    /// Consecutive periods of growing error RMS before the monitor may switch learning off.
    pub monitor_periods: u32,
    /// Relative growth over those periods, beyond the noise allowance, that switches it off.
    pub monitor_margin: f64,
    /// Scale of the PI gains once learning has settled (docs/control.md §8.6), in (0, 1];
    /// 1 keeps the configured gains throughout.
    pub quiet_gain: f64,
    /// Periods of learning without a hold before the quiet gains engage.
    pub quiet_after_periods: u32,
}

impl Default for LearnConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            acts_on: crate::control::learn::ActsOn::Target,
            max_period_s: 10.0,
            gain: 0.5,
            lead_s: None,
            q_window_s: 0.02,
            monitor_periods: 3,
            monitor_margin: 0.2,
            quiet_gain: 0.1,
            quiet_after_periods: 8,
        }
    }
}

/// `[adapt]`: online adaptation of the model's weights (docs/control.md §9). The
/// estimator's rules in seconds; [`crate::rt::adapt::options`] turns them into rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdaptConfig {
    /// Adapt from start (else only after `adapt on`); only in modes ff and 2dof.
    pub enabled: bool,
    /// New data between two updates, s.
    pub update_s: f64,
    /// The window the least squares sees, s.
    pub window_s: f64,
    /// Samples averaged into one row.
    pub decimation: usize,
    /// Newest share of the window held out to judge a candidate, (0, 1).
    pub held_out_share: f64,
    /// Largest move of a weight per update, share of max(γ_n, mean γ⁰).
    pub max_step: f64,
    /// Every weight stays at most this times the largest commissioned weight.
    pub weight_max_factor: f64,
    /// An operator is adapted only when its regressor moved by this share of a full swing.
    pub excitation_share: f64,
    /// No update while the model predicts within this times the noise floor.
    pub noise_floor_factor: f64,
    /// The sensor's σ, m; absent = measured from the readings.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub noise_m: Option<f64>,
    /// Ridge toward the weights in force, relative to the normal equations' mean diagonal.
    pub ridge: f64,
    /// Samples ignored at start and after a lost current, s.
    pub settle_s: f64,
    /// Readings beyond this are not taken as a displacement, m.
    pub max_abs_position_m: f64,
}

impl Default for AdaptConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            update_s: 2.0,
            window_s: 30.0,
            decimation: 10,
            held_out_share: 0.25,
            max_step: 0.25,
            weight_max_factor: 4.0,
            excitation_share: 0.1,
            noise_floor_factor: 1.1,
            noise_m: None,
            ridge: 1e-3,
            settle_s: 0.05,
            max_abs_position_m: 0.01,
        }
    }
}

impl Config {
    /// Parse and validate TOML text; a relative `[model] file` is found from the
    /// working directory.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        Self::from_toml_in(text, None)
    }

    /// [`Self::from_toml`], a relative `[model] file` found in `base` (the config
    /// file's directory) when given.
    pub fn from_toml_in(text: &str, base: Option<&Path>) -> Result<Self, ConfigError> {
        let de = toml::Deserializer::new(text);
        let cfg: Config = serde_path_to_error::deserialize(de).map_err(|e| {
            let key = e.path().to_string();
            let inner = e.into_inner();
            let msg = inner.message().to_string();
            if key == "." || key.is_empty() {
                ConfigError::Syntax(inner.to_string())
            } else {
                ConfigError::Invalid { key, reason: msg }
            }
        })?;
        let mut cfg = cfg;
        if let Some(file) = cfg.model.file.take() {
            cfg.model_from_file(text, &file, base)?;
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// `[model] file`: refused with inline hysteresis keys (naming both), else the
    /// keys read from the file (errors name the file and the key).
    fn model_from_file(
        &mut self,
        text: &str,
        file: &Path,
        base: Option<&Path>,
    ) -> Result<(), ConfigError> {
        use crate::model::hysteresis::{HysteresisModel, HYSTERESIS_KEYS};
        let raw: toml::Table =
            toml::from_str(text).map_err(|e| ConfigError::Syntax(e.to_string()))?;
        if let Some(toml::Value::Table(model)) = raw.get("model") {
            if let Some(k) = HYSTERESIS_KEYS.iter().find(|k| model.contains_key(**k)) {
                return Err(invalid(
                    "model.file",
                    format!(
                        "model.file and model.{k} are both given: the model comes from \
                         the file or from the inline keys, not both"
                    ),
                ));
            }
        }
        let path = match base {
            Some(dir) if file.is_relative() => dir.join(file),
            _ => file.to_path_buf(),
        };
        let m = HysteresisModel::load(&path).map_err(|e| invalid("model.file", e.to_string()))?;
        m.apply_to(&mut self.model);
        self.model.loaded_from = Some(path);
        Ok(())
    }

    /// Load from a file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_in(&text, path.parent()).map_err(|e| match e {
            ConfigError::Syntax(m) => ConfigError::Syntax(format!("{}: {m}", path.display())),
            other => other,
        })
    }

    /// `--config PATH` if given, else [`SYSTEM_CONFIG`] if it exists, else the defaults.
    pub fn resolve(path: Option<&Path>) -> Result<(Self, Option<PathBuf>), ConfigError> {
        match path {
            Some(p) => Ok((Self::load(p)?, Some(p.to_path_buf()))),
            None => {
                let sys = Path::new(SYSTEM_CONFIG);
                if sys.exists() {
                    Ok((Self::load(sys)?, Some(sys.to_path_buf())))
                } else {
                    Ok((Self::default(), None))
                }
            }
        }
    }

    /// The effective config as TOML text (stored in every MCAP's metadata).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("config serializes")
    }

    /// Range checks, each naming its key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let l = &self.loop_;
        positive("loop.rate_hz", l.rate_hz)?;
        if l.rate_hz > 100_000.0 {
            return Err(invalid("loop.rate_hz", "must be at most 100000 Hz"));
        }
        if !(1..=99).contains(&l.priority) {
            return Err(invalid("loop.priority", "must be 1..=99 (SCHED_FIFO)"));
        }
        if !(16..=QUEUE_SAMPLES_MAX).contains(&l.queue_samples) {
            return Err(invalid(
                "loop.queue_samples",
                format!(
                    "{} is outside 16..={QUEUE_SAMPLES_MAX} samples (the queue is allocated \
                     and locked at start: {} bytes per sample, {} MiB at the upper bound)",
                    l.queue_samples,
                    std::mem::size_of::<crate::sample::Sample>(),
                    (QUEUE_SAMPLES_MAX * std::mem::size_of::<crate::sample::Sample>()) >> 20
                ),
            ));
        }
        if let Some(cpu) = l.cpu {
            if cpu >= CPU_SETSIZE {
                return Err(invalid(
                    "loop.cpu",
                    format!("{cpu} is outside 0..{CPU_SETSIZE} (CPU_SETSIZE)"),
                ));
            }
        }
        let c = &self.control;
        positive("control.kp_max", c.kp_max)?;
        positive("control.ki_max", c.ki_max)?;
        bounded("control.kp", c.kp, 0.0, c.kp_max, "A/m", "control.kp_max")?;
        bounded(
            "control.ki",
            c.ki,
            0.0,
            c.ki_max,
            "A/(m·s)",
            "control.ki_max",
        )?;
        positive("control.ki_over_kp_max", c.ki_over_kp_max)?;
        if c.ki > c.ki_over_kp_max * c.kp {
            return Err(invalid(
                "control.ki",
                format!(
                    "{} A/(m·s) is above control.ki_over_kp_max × control.kp = {} × {} \
                     (the integral action may not dominate the proportional one)",
                    c.ki, c.ki_over_kp_max, c.kp
                ),
            ));
        }
        positive("control.filter_hz", c.filter_hz)?;
        if c.filter_hz >= l.rate_hz / 2.0 {
            return Err(invalid(
                "control.filter_hz",
                format!("must be below the Nyquist rate {} Hz", l.rate_hz / 2.0),
            ));
        }
        positive("control.ff_gain", c.ff_gain)?;
        let ff_gain_max = FF_GAIN_TS_MAX * l.rate_hz;
        if c.ff_gain > ff_gain_max {
            return Err(invalid(
                "control.ff_gain",
                format!(
                    "{} 1/s is above {ff_gain_max} 1/s: K·Ts must be at most {FF_GAIN_TS_MAX} \
                     (K at most {FF_GAIN_TS_MAX} × loop.rate_hz)",
                    c.ff_gain
                ),
            ));
        }
        if !(c.ff_lead_s.is_finite() && (0.0..=FF_LEAD_MAX_S).contains(&c.ff_lead_s)) {
            return Err(invalid(
                "control.ff_lead_s",
                format!(
                    "{} s is not between 0 and {FF_LEAD_MAX_S} s (the plant's delay is a few \
                     ms: docs/control.md §3)",
                    c.ff_lead_s
                ),
            ));
        }
        positive("control.current_max", c.current_max)?;
        if c.current_max > CURRENT_LIMIT_A {
            return Err(invalid(
                "control.current_max",
                format!(
                    "{} A is above the amplifier limit of {CURRENT_LIMIT_A} A",
                    c.current_max
                ),
            ));
        }
        finite_nonneg("control.slew_a_per_s", c.slew_a_per_s)?;
        positive("control.max_reference_hz", c.max_reference_hz)?;
        if c.max_reference_hz >= l.rate_hz / 2.0 {
            return Err(invalid(
                "control.max_reference_hz",
                format!(
                    "{} Hz must be below the Nyquist rate {} Hz",
                    c.max_reference_hz,
                    l.rate_hz / 2.0
                ),
            ));
        }
        finite("control.position_min", c.position_min)?;
        finite("control.position_max", c.position_max)?;
        if c.position_max <= c.position_min {
            return Err(invalid(
                "control.position_max",
                "must be greater than control.position_min",
            ));
        }
        if !(2..=MAX_TRAJECTORY_POINTS_LIMIT).contains(&c.max_trajectory_points) {
            return Err(invalid(
                "control.max_trajectory_points",
                format!(
                    "{} must be in [2, {MAX_TRAJECTORY_POINTS_LIMIT}] (a trajectory has at \
                     least 2 points)",
                    c.max_trajectory_points
                ),
            ));
        }
        self.start_reference()?;
        let m = &self.model;
        positive("model.plant_b0", m.plant_b0)?;
        positive("model.plant_a1", m.plant_a1)?;
        positive("model.plant_a0", m.plant_a0)?;
        finite_nonneg("model.delay_s", m.delay_s)?;
        if m.delay_s > DELAY_MAX_S {
            return Err(invalid(
                "model.delay_s",
                format!(
                    "{} s is above {DELAY_MAX_S} s (the mock rig and the simulator hold the \
                     dead time as a line of delay_s × loop.rate_hz samples)",
                    m.delay_s
                ),
            ));
        }
        crate::model::HysteresisModel::from_config(m)
            .validate()
            .map_err(|e| invalid(&e.key, e.reason))?;
        let k = &self.daq.mock;
        finite_nonneg("daq.mock.noise_m", k.noise_m)?;
        finite("daq.mock.gain_error", k.gain_error)?;
        if k.gain_error <= -1.0 {
            return Err(invalid("daq.mock.gain_error", "must be above -1"));
        }
        if k.operators_per_branch == 0 || k.operators_per_branch > 10_000 {
            return Err(invalid(
                "daq.mock.operators_per_branch",
                "must be 1..=10000",
            ));
        }
        finite_nonneg("daq.mock.spread_a", k.spread_a)?;
        finite_nonneg("daq.mock.dropout_rate", k.dropout_rate)?;
        if k.dropout_rate > 1.0 {
            return Err(invalid(
                "daq.mock.dropout_rate",
                "is a probability in [0, 1]",
            ));
        }
        finite("daq.mock.stuck_at_s", k.stuck_at_s)?;
        finite_nonneg("daq.mock.stuck_for_s", k.stuck_for_s)?;
        finite("daq.mock.burst_at_s", k.burst_at_s)?;
        finite_nonneg("daq.mock.burst_for_s", k.burst_for_s)?;
        finite_nonneg("daq.mock.burst_noise_m", k.burst_noise_m)?;
        finite_nonneg("daq.mock.warmup_s", k.warmup_s)?;
        finite_nonneg("daq.mock.warmup_gain_drop", k.warmup_gain_drop)?;
        if k.warmup_gain_drop >= 1.0 {
            return Err(invalid(
                "daq.mock.warmup_gain_drop",
                format!(
                    "{} must be below 1 (a drop of 1 leaves the rig without gain)",
                    k.warmup_gain_drop
                ),
            ));
        }
        finite(
            "daq.mock.warmup_threshold_shift_a",
            k.warmup_threshold_shift_a,
        )?;
        if k.warmup_threshold_shift_a.abs() > CURRENT_LIMIT_A {
            return Err(invalid(
                "daq.mock.warmup_threshold_shift_a",
                format!(
                    "{} A moves the thresholds by more than the amplifier's range of \
                     {CURRENT_LIMIT_A} A",
                    k.warmup_threshold_shift_a
                ),
            ));
        }
        if k.warmup_s == 0.0 && (k.warmup_gain_drop != 0.0 || k.warmup_threshold_shift_a != 0.0) {
            return Err(invalid(
                "daq.mock.warmup_s",
                "is 0 (no warm-up) but daq.mock.warmup_gain_drop or \
                 daq.mock.warmup_threshold_shift_a is set: give the warm-up's duration",
            ));
        }
        let i = &self.daq.iio;
        nonzero_finite("daq.iio.sensor_m_per_mv", i.sensor_m_per_mv)?;
        finite("daq.iio.sensor_offset_m", i.sensor_offset_m)?;
        nonzero_finite("daq.iio.amplifier_a_per_mv", i.amplifier_a_per_mv)?;
        for (key, ch) in [
            ("daq.iio.position_channel", &i.position_channel),
            ("daq.iio.current_channel", &i.current_channel),
        ] {
            if ch.is_empty() || !ch.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
                return Err(invalid(key, format!("`{ch}` is not an IIO channel name")));
            }
        }
        let s = &self.daq.serial;
        if s.baud == 0 || s.baud > BAUD_MAX {
            return Err(invalid(
                "daq.serial.baud",
                format!("{} is outside 1..={BAUD_MAX}", s.baud),
            ));
        }
        positive("daq.serial.timeout_ms", s.timeout_ms)?;
        if s.timeout_ms > SERIAL_TIMEOUT_MAX_MS {
            return Err(invalid(
                "daq.serial.timeout_ms",
                format!(
                    "{} ms is above {SERIAL_TIMEOUT_MAX_MS} ms (a cycle waits this long for \
                     a sample)",
                    s.timeout_ms
                ),
            ));
        }
        if s.safe_after_timeouts == 0 {
            return Err(invalid(
                "daq.serial.safe_after_timeouts",
                "must be at least 1",
            ));
        }
        if !(s.max_frame_loss > 0.0 && s.max_frame_loss <= 1.0) {
            return Err(invalid(
                "daq.serial.max_frame_loss",
                format!(
                    "must be a fraction in (0, 1] (0.25 = 16 of the last 64 frames), got {}",
                    s.max_frame_loss
                ),
            ));
        }
        nonzero_finite("daq.serial.position_scale", s.position_scale)?;
        finite("daq.serial.position_offset", s.position_offset)?;
        positive("daq.serial.current_scale", s.current_scale)?;
        finite("daq.serial.current_offset", s.current_offset)?;
        let path_len = self.socket.path.as_os_str().len();
        if path_len == 0 {
            return Err(invalid("socket.path", "must not be empty"));
        }
        if path_len > SOCKET_PATH_MAX_BYTES {
            return Err(invalid(
                "socket.path",
                format!(
                    "`{}` is {path_len} bytes, longer than the {SOCKET_PATH_MAX_BYTES} bytes a \
                     Unix socket address holds",
                    self.socket.path.display()
                ),
            ));
        }
        let mode = self.socket.mode_bits()?;
        if mode & 0o002 != 0 && !self.socket.allow_world_writable {
            return Err(invalid(
                "socket.mode",
                format!(
                    "\"{}\" lets every user on the machine write to the socket (and move the \
                     actuator); use a group (e.g. \"0660\" with socket.group), or set \
                     socket.allow_world_writable = true",
                    self.socket.mode
                ),
            ));
        }
        let g = &self.log;
        if g.dir.as_os_str().is_empty() {
            return Err(invalid("log.dir", "must not be empty"));
        }
        finite_nonneg("log.rotate_mb", g.rotate_mb)?;
        if g.rotate_mb > ROTATE_MB_MAX {
            return Err(invalid(
                "log.rotate_mb",
                format!(
                    "{} MiB is above {ROTATE_MB_MAX} MiB (the open file's chunk index is \
                     held in memory until it rotates)",
                    g.rotate_mb
                ),
            ));
        }
        if !(1..=FLUSH_MS_MAX).contains(&g.flush_ms) {
            return Err(invalid(
                "log.flush_ms",
                format!("{} is outside 1..={FLUSH_MS_MAX} ms", g.flush_ms),
            ));
        }
        self.validate_learn()?;
        self.validate_adapt()?;
        Ok(())
    }

    /// The `[adapt]` section, each check naming its key; then the estimator's own check
    /// of the rules it derives (its option names mapped back to the keys).
    fn validate_adapt(&self) -> Result<(), ConfigError> {
        let a = &self.adapt;
        let rate = self.loop_.rate_hz;
        if !(1..=100_000).contains(&a.decimation) {
            return Err(invalid(
                "adapt.decimation",
                format!("{} is outside 1..=100000 samples", a.decimation),
            ));
        }
        positive("adapt.window_s", a.window_s)?;
        positive("adapt.update_s", a.update_s)?;
        let rows = |s: f64| s * rate / a.decimation as f64;
        if !(20.0..=1e6).contains(&rows(a.window_s).round()) {
            return Err(invalid(
                "adapt.window_s",
                format!(
                    "{} s is {:.0} rows of adapt.decimation = {} samples at {rate} Hz;                      give 20 ..= 1000000 rows",
                    a.window_s,
                    rows(a.window_s),
                    a.decimation
                ),
            ));
        }
        if a.update_s > a.window_s || rows(a.update_s).round() < 1.0 {
            return Err(invalid(
                "adapt.update_s",
                format!(
                    "{} s must be at least one row ({} samples) and at most adapt.window_s = {} s",
                    a.update_s, a.decimation, a.window_s
                ),
            ));
        }
        finite_nonneg("adapt.settle_s", a.settle_s)?;
        if a.settle_s > a.window_s {
            return Err(invalid(
                "adapt.settle_s",
                format!(
                    "{} s is above adapt.window_s = {} s",
                    a.settle_s, a.window_s
                ),
            ));
        }
        let opts = crate::rt::adapt::options(a, rate);
        opts.check().map_err(|e| {
            let crate::analysis::adapt::AdaptError::BadInput { what, why } = e;
            let key = match what {
                "window_rows" => "adapt.window_s".to_string(),
                "min_new_rows" => "adapt.update_s".to_string(),
                "settle_samples" => "adapt.settle_s".to_string(),
                other => format!("adapt.{other}"),
            };
            invalid(&key, why)
        })
    }

    /// The `[learn]` section, each check naming its key.
    fn validate_learn(&self) -> Result<(), ConfigError> {
        let l = &self.learn;
        positive("learn.max_period_s", l.max_period_s)?;
        let samples = l.max_period_s * self.loop_.rate_hz;
        if samples > LEARN_PERIOD_SAMPLES_MAX {
            return Err(invalid(
                "learn.max_period_s",
                format!(
                    "{} s is {samples} samples at loop.rate_hz = {} Hz, above \
                     {LEARN_PERIOD_SAMPLES_MAX} (the table is allocated at start)",
                    l.max_period_s, self.loop_.rate_hz
                ),
            ));
        }
        positive("learn.gain", l.gain)?;
        if l.gain > 1.0 {
            return Err(invalid(
                "learn.gain",
                format!(
                    "{} is above 1 (a period's error would be over-corrected)",
                    l.gain
                ),
            ));
        }
        if let Some(lead) = l.lead_s {
            finite("learn.lead_s", lead)?;
            if lead.abs() > l.max_period_s {
                return Err(invalid(
                    "learn.lead_s",
                    format!(
                        "|{lead}| s is above learn.max_period_s = {} s",
                        l.max_period_s
                    ),
                ));
            }
        }
        finite_nonneg("learn.q_window_s", l.q_window_s)?;
        if l.q_window_s > l.max_period_s / 2.0 {
            return Err(invalid(
                "learn.q_window_s",
                format!(
                    "{} s is above half of learn.max_period_s = {} s",
                    l.q_window_s, l.max_period_s
                ),
            ));
        }
        let max = crate::control::learn::MONITOR_PERIODS_MAX;
        if !(1..=max).contains(&l.monitor_periods) {
            return Err(invalid(
                "learn.monitor_periods",
                format!("{} is outside 1..={max}", l.monitor_periods),
            ));
        }
        finite_nonneg("learn.monitor_margin", l.monitor_margin)?;
        positive("learn.quiet_gain", l.quiet_gain)?;
        if l.quiet_gain > 1.0 {
            return Err(invalid(
                "learn.quiet_gain",
                format!(
                    "{} is above 1 (the quiet gains only ever lower the configured ones)",
                    l.quiet_gain
                ),
            ));
        }
        let max = crate::control::learn::QUIET_AFTER_PERIODS_MAX;
        if !(1..=max).contains(&l.quiet_after_periods) {
            return Err(invalid(
                "learn.quiet_after_periods",
                format!("{} is outside 1..={max}", l.quiet_after_periods),
            ));
        }
        Ok(())
    }

    /// `control.reference` parsed and checked against the mode at start.
    pub fn start_reference(&self) -> Result<Option<crate::control::Reference>, ConfigError> {
        let Some(text) = &self.control.reference else {
            return Ok(None);
        };
        let key = "control.reference";
        let seg = crate::control::reference_text::parse_reference(text)
            .map_err(|e| invalid(key, e.to_string()))?;
        if seg.duration.is_some() {
            return Err(invalid(
                key,
                "`for=` has no meaning for the reference at start",
            ));
        }
        let cmd = crate::control::Command::Reference(seg.reference);
        crate::control::validate(
            &cmd,
            self.control.mode,
            &crate::control::Limits::from_config(self),
        )
        .map_err(|e| invalid(key, e.to_string()))?;
        Ok(Some(seg.reference))
    }

    /// Control period Ts, s.
    pub fn period_s(&self) -> f64 {
        1.0 / self.loop_.rate_hz
    }

    /// `control.ff_lead_s` in whole cycles of `loop.rate_hz`.
    pub fn ff_lead_cycles(&self) -> u64 {
        (self.control.ff_lead_s * self.loop_.rate_hz)
            .round()
            .max(0.0) as u64
    }
}

fn finite(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(invalid(key, format!("{v} is not a finite number")))
    }
}

fn finite_nonneg(key: &str, v: f64) -> Result<(), ConfigError> {
    finite(key, v)?;
    if v < 0.0 {
        return Err(invalid(key, format!("{v} must not be negative")));
    }
    Ok(())
}

fn positive(key: &str, v: f64) -> Result<(), ConfigError> {
    finite(key, v)?;
    if v <= 0.0 {
        return Err(invalid(key, format!("{v} must be positive")));
    }
    Ok(())
}

/// `lo ≤ v ≤ hi`, `hi` being the config key `bound_key`.
fn bounded(
    key: &str,
    v: f64,
    lo: f64,
    hi: f64,
    unit: &str,
    bound_key: &str,
) -> Result<(), ConfigError> {
    finite_nonneg(key, v)?;
    if v < lo || v > hi {
        return Err(invalid(
            key,
            format!("{v} {unit} is outside {lo} ..= {hi} {unit} ({bound_key} = {hi})"),
        ));
    }
    Ok(())
}

fn nonzero_finite(key: &str, v: f64) -> Result<(), ConfigError> {
    finite(key, v)?;
    if v == 0.0 {
        return Err(invalid(key, "must not be zero"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(text: &str) -> String {
        Config::from_toml(text).unwrap_err().to_string()
    }

    #[test]
    fn shipped_file_equals_defaults() {
        let text = include_str!("../config/msmd.toml");
        assert_eq!(Config::from_toml(text).unwrap(), Config::default());
    }

    #[test]
    fn empty_file_is_defaults() {
        assert_eq!(Config::from_toml("").unwrap(), Config::default());
    }

    #[test]
    fn round_trips_through_toml() {
        let c = Config::default();
        assert_eq!(Config::from_toml(&c.to_toml()).unwrap(), c);
    }

    #[test]
    fn the_default_gain_bounds_keep_the_loop_stable_at_the_steepest_slope() {
        // Every (kp, ki) the defaults accept — kp ≤ kp_max, ki ≤ ki_max and
        // ki ≤ ki_over_kp_max·kp — on a grid over that region including its corners,
        // keeps positive margins at the default model's steepest KP slope.
        use crate::analysis::margins::{slope_range, LoopModel};
        let cfg = Config::default();
        let c = &cfg.control;
        let (_, steep) = slope_range(&crate::model::KpHysteresis::from_config(&cfg.model));
        let lm = LoopModel::from_config(&cfg);
        let mut worst = (f64::INFINITY, f64::INFINITY, 0.0, 0.0);
        let n = 8;
        for i in 1..=n {
            let kp = c.kp_max * i as f64 / n as f64;
            let ki_top = c.ki_max.min(c.ki_over_kp_max * kp);
            for j in 0..=n {
                let ki = ki_top * j as f64 / n as f64;
                let m = lm.with_gains(kp, ki).margins(steep);
                let gm = m.gain_margin_db.unwrap_or(f64::INFINITY);
                let pm = m.phase_margin_deg.unwrap_or(f64::INFINITY);
                assert!(gm > 1.5 && pm > 5.0, "kp {kp} ki {ki}: {m:?}");
                if gm < worst.0 {
                    worst = (gm, pm, kp, ki);
                }
            }
        }
        // The worst case is the corner (kp_max, ki_max), and only just stable: a
        // bound, not a tuning.
        assert_eq!((worst.2, worst.3), (c.kp_max, c.ki_max));
        assert!(worst.0 < 4.0 && worst.1 < 15.0, "{worst:?}");
        // Without the ratio bound, a nearly pure integral controller in the box is
        // unstable there.
        let m = lm.with_gains(0.01 * c.kp_max, c.ki_max).margins(steep);
        assert!(m.gain_margin_db.unwrap() < 0.0, "{m:?}");
        // The seed's gains and what `msmctl tune` proposes by default are inside.
        for (kp, ki) in [(c.kp, c.ki), (1.36e4, 5.21e5)] {
            assert!(kp <= c.kp_max && ki <= c.ki_max && ki <= c.ki_over_kp_max * kp);
        }
    }

    #[test]
    fn values_that_would_be_unsafe_or_fail_at_start_are_refused() {
        let long_path = format!("/tmp/{}", "s".repeat(SOCKET_PATH_MAX_BYTES - 5));
        assert_eq!(long_path.len(), SOCKET_PATH_MAX_BYTES);
        let too_long = format!("{long_path}x");
        for (text, needles) in [
            ("[control]\nkp = 1e308\n", &["control.kp", "control.kp_max = 20000"][..]),
            ("[control]\nki = 1e308\n", &["control.ki", "control.ki_max = 550000"]),
            ("[control]\nkp_max = 0\n", &["control.kp_max", "positive"]),
            ("[control]\nkp = 0\n", &["control.ki", "control.ki_over_kp_max"]),
            ("[control]\nkp = 2000\nki = 3e5\n", &["control.ki", "100 × 2000"]),
            ("[control]\nki_max = inf\n", &["control.ki_max", "finite"]),
            ("[control]\nff_gain = 1e9\n", &["control.ff_gain", "20000 1/s"]),
            ("[control]\nff_lead_s = 0.2\n", &["control.ff_lead_s", "0.05 s"]),
            ("[control]\nff_lead_s = -0.001\n", &["control.ff_lead_s", "between 0"]),
            ("[control]\nff_lead_s = nan\n", &["control.ff_lead_s"]),
            ("[control]\nmax_reference_hz = 1000\n", &["control.max_reference_hz", "Nyquist"]),
            ("[control]\nmax_reference_hz = 0\n", &["control.max_reference_hz", "positive"]),
            (
                "[control]\nmode = \"current\"\nreference = \"sine:offset=2.5A,amplitude=2.5A,frequency=999.9Hz\"\n",
                &["control.reference", "control.max_reference_hz = 1e2 Hz"],
            ),
            (
                "[control]\nmode = \"current\"\nreference = \"ramp:value=5A,rate=1e6A/s\"\n",
                &["control.reference", "steepest slope"],
            ),
            ("[daq.serial]\ntimeout_ms = 1e300\n", &["daq.serial.timeout_ms", "1000 ms"]),
            ("[daq.serial]\nbaud = 0\n", &["daq.serial.baud", "1..=12000000"]),
            ("[daq.serial]\nbaud = 4000000000\n", &["daq.serial.baud", "1..=12000000"]),
            ("[loop]\nqueue_samples = 100000000000\n", &["loop.queue_samples", "16777216", "MiB"]),
            ("[loop]\ncpu = 5000\n", &["loop.cpu", "0..1024"]),
            ("[log]\ndir = \"\"\n", &["log.dir", "empty"]),
            ("[log]\nrotate_mb = 1e300\n", &["log.rotate_mb", "16384 MiB"]),
            ("[log]\nflush_ms = 0\n", &["log.flush_ms", "1..=60000"]),
            ("[log]\nflush_ms = 100000000\n", &["log.flush_ms", "1..=60000"]),
            ("[socket]\npath = \"\"\n", &["socket.path", "empty"]),
            ("[model]\ndelay_s = 1e300\n", &["model.delay_s", "1 s"]),
            (&format!("[socket]\npath = \"{too_long}\"\n"), &["socket.path", "108 bytes", "107"]),
            ("[socket]\nmode = \"0666\"\n", &["socket.mode", "0666", "allow_world_writable"]),
            ("[socket]\nmode = \"0662\"\n", &["socket.mode", "0662", "allow_world_writable"]),
        ] {
            let e = err(text);
            for n in needles {
                assert!(e.contains(n), "{text:?}: {e:?} lacks {n:?}");
            }
        }
        for ok in [
            format!("[socket]\npath = \"{long_path}\"\n"),
            "[socket]\nmode = \"0666\"\nallow_world_writable = true\n".into(),
            "[socket]\nmode = \"0664\"\n".into(),
            "[control]\nkp = 20000\nki = 550000\n".into(),
            "[control]\nkp_max = 1e5\nkp = 5e4\n".into(),
            "[control]\nff_gain = 20000\n".into(),
            "[control]\nmax_reference_hz = 999\n".into(),
            "[loop]\nqueue_samples = 16777216\ncpu = 1023\n".into(),
            "[daq.serial]\ntimeout_ms = 1000\n".into(),
            "[log]\nflush_ms = 60000\nrotate_mb = 16384\n".into(),
            "[model]\ndelay_s = 1\n".into(),
        ] {
            assert!(
                Config::from_toml(&ok).is_ok(),
                "{ok}: {:?}",
                Config::from_toml(&ok)
            );
        }
    }

    #[test]
    fn bad_learn_sections_name_the_key() {
        for (text, needles) in [
            (
                "[learn]\nmax_period_s = 0\n",
                &["learn.max_period_s", "positive"][..],
            ),
            (
                "[learn]\nmax_period_s = 1e6\n",
                &["learn.max_period_s", "samples"],
            ),
            ("[learn]\ngain = 1.5\n", &["learn.gain", "above 1"]),
            ("[learn]\ngain = 0\n", &["learn.gain", "positive"]),
            ("[learn]\nlead_s = 20\n", &["learn.lead_s", "max_period_s"]),
            ("[learn]\nlead_s = nan\n", &["learn.lead_s", "finite"]),
            (
                "[learn]\nq_window_s = -1\n",
                &["learn.q_window_s", "negative"],
            ),
            ("[learn]\nq_window_s = 6\n", &["learn.q_window_s", "half"]),
            (
                "[learn]\nmonitor_periods = 0\n",
                &["learn.monitor_periods", "1..=16"],
            ),
            (
                "[learn]\nmonitor_margin = inf\n",
                &["learn.monitor_margin", "finite"],
            ),
            ("[learn]\nacts_on = \"pi\"\n", &["learn.acts_on"]),
            (
                "[learn]\nquiet_gain = 0\n",
                &["learn.quiet_gain", "positive"],
            ),
            (
                "[learn]\nquiet_gain = 1.5\n",
                &["learn.quiet_gain", "above 1"],
            ),
            (
                "[learn]\nquiet_after_periods = 0\n",
                &["learn.quiet_after_periods", "1..="],
            ),
        ] {
            let e = err(text);
            for n in needles {
                assert!(e.contains(n), "{text:?}: {e:?} lacks {n:?}");
            }
        }
        let ok = "[learn]\nenabled = true\nacts_on = \"current\"\nlead_s = -0.1\n";
        let cfg = Config::from_toml(ok).unwrap();
        assert!(cfg.learn.enabled && cfg.learn.lead_s == Some(-0.1));
    }

    #[test]
    fn bad_configs_name_the_key() {
        let e = err("[control]\nkpp = 1.0\n");
        assert!(e.contains("kpp"), "{e}");
        let e = err("[control]\nkp = nan\n");
        assert!(e.contains("control.kp") && e.contains("finite"), "{e}");
        let e = err("[control]\ncurrent_max = 6.0\n");
        assert!(
            e.contains("control.current_max") && e.contains("5 A"),
            "{e}"
        );
        let e = err("[loop]\nrate_hz = 0\n");
        assert!(e.contains("loop.rate_hz"), "{e}");
        let e = err("[loop]\nrate_hz = \"fast\"\n");
        assert!(e.contains("loop.rate_hz"), "{e}");
        let e = err("[model]\nalpha = [1.0]\n");
        assert!(e.contains("model.beta"), "{e}");
        let e = err("[daq]\nbackend = \"usb\"\n");
        assert!(e.contains("daq.backend"), "{e}");
        let e = err("[socket]\nmode = \"rw\"\n");
        assert!(e.contains("socket.mode"), "{e}");
        let e = err("[control]\nmode = \"2dof\"\nreference = \"step:value=2mm\"\n");
        assert!(
            e.contains("control.reference") && e.contains("outside the limits"),
            "{e}"
        );
        let e = err("[control]\nreference = \"step:value=100um\"\n");
        assert!(
            e.contains("control.reference") && e.contains("mode is off"),
            "{e}"
        );
        let ok = "[control]\nmode = \"2dof\"\nreference = \"sine:offset=200um,amplitude=100um,frequency=1Hz\"\n";
        assert!(Config::from_toml(ok)
            .unwrap()
            .start_reference()
            .unwrap()
            .is_some());
        let e = err("[bogus]\nx = 1\n");
        assert!(e.contains("bogus"), "{e}");
    }

    #[test]
    fn bad_adapt_sections_name_the_key() {
        for (text, want) in [
            ("[adapt]\ndecimation = 0\n", &["adapt.decimation"][..]),
            ("[adapt]\nwindow_s = 0\n", &["adapt.window_s", "positive"]),
            ("[adapt]\nwindow_s = 0.05\n", &["adapt.window_s", "rows"]),
            ("[adapt]\nupdate_s = 40\n", &["adapt.update_s", "window_s"]),
            ("[adapt]\nupdate_s = nan\n", &["adapt.update_s", "finite"]),
            ("[adapt]\nheld_out_share = 1\n", &["adapt.held_out_share"]),
            ("[adapt]\nmax_step = 0\n", &["adapt.max_step"]),
            (
                "[adapt]\nweight_max_factor = 0.5\n",
                &["adapt.weight_max_factor"],
            ),
            ("[adapt]\nnoise_m = -1e-6\n", &["adapt.noise_m"]),
            ("[adapt]\nridge = -1\n", &["adapt.ridge"]),
            ("[adapt]\nsettle_s = -1\n", &["adapt.settle_s"]),
            (
                "[adapt]\nmax_abs_position_m = 0\n",
                &["adapt.max_abs_position_m"],
            ),
            ("[adapt]\nspeed = 1\n", &["speed"]),
        ] {
            let e = Config::from_toml(text).unwrap_err().to_string();
            for w in want {
                assert!(e.contains(w), "{text}: {e}");
            }
        }
        let ok = "[adapt]\nenabled = true\nupdate_s = 1.0\nwindow_s = 5.0\nnoise_m = 8e-6\n";
        let c = Config::from_toml(ok).unwrap();
        assert!(c.adapt.enabled && c.adapt.noise_m == Some(8e-6));
        assert_eq!(Config::from_toml(&c.to_toml()).unwrap(), c);
    }

    #[test]
    fn mock_warmup_keys_are_checked_by_name() {
        let ok = "[daq.mock]\nwarmup_s = 60.0\nwarmup_gain_drop = 0.1\nwarmup_threshold_shift_a = -0.2\n";
        let c = Config::from_toml(ok).unwrap();
        assert_eq!(c.daq.mock.warmup_s, 60.0);
        assert_eq!(c.daq.mock.warmup_threshold_shift_a, -0.2);
        for (text, key) in [
            ("warmup_s = -1.0", "daq.mock.warmup_s"),
            (
                "warmup_s = 10.0\nwarmup_gain_drop = 1.0",
                "daq.mock.warmup_gain_drop",
            ),
            (
                "warmup_s = 10.0\nwarmup_gain_drop = -0.1",
                "daq.mock.warmup_gain_drop",
            ),
            (
                "warmup_s = 10.0\nwarmup_threshold_shift_a = 6.0",
                "daq.mock.warmup_threshold_shift_a",
            ),
            ("warmup_gain_drop = 0.1", "daq.mock.warmup_s"),
        ] {
            let e = err(&format!("[daq.mock]\n{text}\n"));
            assert!(e.contains(key), "{text}: {e}");
        }
    }
}
