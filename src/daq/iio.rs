//! The Linux Industrial I/O backend over sysfs (docs/daq.md, IIO), host-clocked.
//!
//! Start-up opens `in_<ch>_raw` and `out_<ch>_raw` once and reads the scales and
//! offsets; each cycle is one `pread` and one `pwrite` at offset 0 through fixed
//! stack buffers, so [`Daq::read`] and [`Daq::write`] never allocate. No libiio.

use std::fs::{File, OpenOptions};
use std::os::fd::AsRawFd;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use crate::config::{Config, IioConfig};
use crate::daq::{claim, Clocking, Daq, DaqCounters, DaqError, DaqFault, EmergencyZero};

/// `f_type` of sysfs (linux/magic.h): its attributes must not be truncated.
const SYSFS_MAGIC: i64 = 0x6265_6572;

/// Longest raw value text accepted, bytes (an i64 and a newline fit easily).
pub const RAW_MAX: usize = 32;

/// How long the loop rides through failed cycles before its safe state, s.
const SAFE_AFTER_S: f64 = 0.01;

/// The calibration read at start: `mv = (raw + offset) · scale`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChannelScale {
    /// mV per LSB.
    pub scale: f64,
    /// LSB.
    pub offset: f64,
}

struct Open {
    adc: File,
    dac: File,
    adc_scale: ChannelScale,
    dac_scale: ChannelScale,
    /// Truncate the DAC file after each write (a regular file, not sysfs).
    truncate: bool,
    last_len: usize,
    /// Held while the device is driven (docs/service.md, "One daemon per device").
    _claim: File,
}

/// docs/daq.md, IIO. Build with [`IioDaq::new`], then [`Daq::start`].
pub struct IioDaq {
    cfg: IioConfig,
    rate_hz: f64,
    open: Option<Open>,
    counters: DaqCounters,
}

/// Parse a sysfs integer (`"-123\n"`) without allocating.
pub fn parse_raw(text: &[u8]) -> Option<i64> {
    std::str::from_utf8(text).ok()?.trim().parse().ok()
}

/// Write `v` as decimal text and a newline into `buf`; returns the length.
pub fn format_raw(v: i64, buf: &mut [u8; RAW_MAX]) -> usize {
    let mut digits = [0u8; 20];
    let mut n = 0;
    let mut u = v.unsigned_abs();
    loop {
        digits[n] = b'0' + (u % 10) as u8;
        n += 1;
        u /= 10;
        if u == 0 {
            break;
        }
    }
    let mut len = 0;
    if v < 0 {
        buf[0] = b'-';
        len = 1;
    }
    for i in (0..n).rev() {
        buf[len] = digits[i];
        len += 1;
    }
    buf[len] = b'\n';
    len + 1
}

fn read_text(path: &Path) -> Result<String, DaqError> {
    std::fs::read_to_string(path)
        .map_err(|e| DaqError(format!("iio: cannot read {}: {e}", path.display())))
}

fn read_number(path: &Path) -> Result<f64, DaqError> {
    let text = read_text(path)?;
    let v: f64 = text.trim().parse().map_err(|_| {
        DaqError(format!(
            "iio: {} holds `{}`, not a number",
            path.display(),
            text.trim()
        ))
    })?;
    if !v.is_finite() {
        return Err(DaqError(format!(
            "iio: {} holds `{}`, not a finite number",
            path.display(),
            text.trim()
        )));
    }
    Ok(v)
}

/// The channel type without its index: `voltage0` → `voltage` (the shared form).
fn channel_type(channel: &str) -> &str {
    channel.trim_end_matches(|c: char| c.is_ascii_digit())
}

/// `<dir>_<ch>_<attr>` first, then the shared `<dir>_<type>_<attr>`; `None` if neither
/// exists.
fn find_attr(device: &Path, dir: &str, channel: &str, attr: &str) -> Option<PathBuf> {
    let own = device.join(format!("{dir}_{channel}_{attr}"));
    if own.exists() {
        return Some(own);
    }
    let shared = device.join(format!("{dir}_{}_{attr}", channel_type(channel)));
    shared.exists().then_some(shared)
}

/// Scale (required) and offset (optional, 0) of one channel, docs/daq.md, IIO.
pub fn channel_scale(device: &Path, dir: &str, channel: &str) -> Result<ChannelScale, DaqError> {
    let scale_path = find_attr(device, dir, channel, "scale").ok_or_else(|| {
        DaqError(format!(
            "iio: neither {} nor {} exists",
            device.join(format!("{dir}_{channel}_scale")).display(),
            device
                .join(format!("{dir}_{}_scale", channel_type(channel)))
                .display()
        ))
    })?;
    let scale = read_number(&scale_path)?;
    if scale == 0.0 {
        return Err(DaqError(format!(
            "iio: {} is 0; the channel cannot be calibrated",
            scale_path.display()
        )));
    }
    let offset = match find_attr(device, dir, channel, "offset") {
        Some(p) => read_number(&p)?,
        None => 0.0,
    };
    Ok(ChannelScale { scale, offset })
}

fn errno_fault(e: &std::io::Error) -> DaqFault {
    match e.raw_os_error() {
        Some(libc::ENODEV) | Some(libc::ENOENT) | Some(libc::ENXIO) => DaqFault::Disconnected,
        Some(n) => DaqFault::Io(n),
        None => DaqFault::Io(0),
    }
}

/// A descriptor whose file was removed (the device went away).
fn vanished(f: &File) -> bool {
    // SAFETY: fstat on an open descriptor into a zeroed stat.
    let mut st: libc::stat = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::fstat(f.as_raw_fd(), &mut st) };
    r != 0 || st.st_nlink == 0
}

fn is_sysfs(f: &File) -> bool {
    // SAFETY: fstatfs on an open descriptor into a zeroed statfs.
    let mut fs: libc::statfs = unsafe { std::mem::zeroed() };
    unsafe { libc::fstatfs(f.as_raw_fd(), &mut fs) == 0 && fs.f_type as i64 == SYSFS_MAGIC }
}

/// Open `out_<channel>_raw` and write the code for 0 A: `round(−offset)`, which needs
/// the channel's offset (0 if absent) but not its scale. Returns the open DAC, its
/// path and the calibration used for the code.
fn open_dac_at_zero(dev: &Path, channel: &str) -> Result<(File, PathBuf, ChannelScale), DaqError> {
    let path = dev.join(format!("out_{channel}_raw"));
    let dac = OpenOptions::new()
        .write(true)
        .open(&path)
        .map_err(|e| DaqError(format!("iio: cannot open {}: {e}", path.display())))?;
    let offset = match find_attr(dev, "out", channel, "offset") {
        Some(p) => read_number(&p)?,
        None => 0.0,
    };
    let zero = ChannelScale { scale: 1.0, offset };
    let mut buf = [0u8; RAW_MAX];
    let len = format_raw((-offset).round() as i64, &mut buf);
    let written = dac.write_at(&buf[..len], 0);
    if !matches!(written, Ok(n) if n == len) {
        let why = written.map_or_else(|e| e.to_string(), |n| format!("short write of {n} bytes"));
        return Err(DaqError(format!(
            "iio: cannot write 0 A to {}: {why}",
            path.display()
        )));
    }
    if !is_sysfs(&dac) {
        // A regular file (a test tree): drop whatever longer text was there.
        let _ = dac.set_len(len as u64);
    }
    Ok((dac, path, zero))
}

/// `msmd --zero-output` on IIO: claim the device, write the code for 0 A to its output
/// channel, nothing else (the ADC, the name and the scales are not read, so a broken
/// input side cannot stop it). Returns what was written where.
pub fn zero_output(device: &Path, channel: &str) -> Result<String, DaqError> {
    if !device.is_dir() {
        return Err(DaqError(format!(
            "iio: device directory {} does not exist",
            device.display()
        )));
    }
    let _claim = claim::claim_dir(device).map_err(|e| DaqError(format!("iio: {e}")))?;
    let (_dac, path, zero) = open_dac_at_zero(device, channel)?;
    Ok(format!(
        "iio: wrote code {} (0 A) to {}",
        (-zero.offset).round() as i64,
        path.display()
    ))
}

impl IioDaq {
    /// Nothing is opened here; [`Daq::start`] opens and calibrates.
    pub fn new(cfg: &Config) -> Self {
        Self {
            cfg: cfg.daq.iio.clone(),
            rate_hz: cfg.loop_.rate_hz,
            open: None,
            counters: DaqCounters::default(),
        }
    }

    /// ADC and DAC calibration read at start (None before [`Daq::start`]).
    pub fn scales(&self) -> Option<(ChannelScale, ChannelScale)> {
        self.open.as_ref().map(|o| (o.adc_scale, o.dac_scale))
    }

    /// Position for an ADC code, m: `mv = (raw + offset)·scale`,
    /// `position = mv·sensor_m_per_mv + sensor_offset_m`.
    pub fn position(&self, s: ChannelScale, raw: i64) -> f64 {
        let mv = (raw as f64 + s.offset) * s.scale;
        mv * self.cfg.sensor_m_per_mv + self.cfg.sensor_offset_m
    }

    /// DAC code for a current, A: `raw = round(current / amplifier_a_per_mv / scale −
    /// offset)`; not-a-number commands 0 A.
    pub fn dac_code(&self, s: ChannelScale, current: f64) -> i64 {
        let current = if current.is_finite() { current } else { 0.0 };
        let mv = current / self.cfg.amplifier_a_per_mv;
        (mv / s.scale - s.offset).round() as i64
    }

    fn write_code(&mut self, current: f64) -> Result<(), DaqFault> {
        let Some(o) = self.open.as_ref() else {
            return Err(DaqFault::Disconnected);
        };
        let code = self.dac_code(o.dac_scale, current);
        let o = self.open.as_mut().expect("checked above");
        let mut buf = [0u8; RAW_MAX];
        let len = format_raw(code, &mut buf);
        if vanished(&o.dac) {
            return Err(DaqFault::Disconnected);
        }
        match o.dac.write_at(&buf[..len], 0) {
            Ok(n) if n == len => {}
            Ok(_) => return Err(DaqFault::Io(libc::EIO)),
            Err(e) => return Err(errno_fault(&e)),
        }
        if o.truncate && len < o.last_len {
            o.dac.set_len(len as u64).map_err(|e| errno_fault(&e))?;
        }
        o.last_len = len;
        Ok(())
    }
}

impl Daq for IioDaq {
    fn name(&self) -> &'static str {
        "iio"
    }

    fn clocking(&self) -> Clocking {
        Clocking::Host
    }

    fn safe_after_faults(&self) -> u32 {
        ((SAFE_AFTER_S * self.rate_hz).ceil() as u32).max(1)
    }

    fn start(&mut self) -> Result<(), DaqError> {
        let dev = self.cfg.device.clone();
        if !dev.is_dir() {
            return Err(DaqError(format!(
                "iio: device directory {} does not exist",
                dev.display()
            )));
        }
        let claim = claim::claim_dir(&dev).map_err(|e| DaqError(format!("iio: {e}")))?;
        if let Some(want) = &self.cfg.name {
            let path = dev.join("name");
            let got = read_text(&path)?;
            if got.trim() != want {
                return Err(DaqError(format!(
                    "iio: {} is `{}`, but daq.iio.name is `{want}`",
                    path.display(),
                    got.trim()
                )));
            }
        }
        // The output first: whatever is wrong with the rest of the tree, the DAC is
        // at 0 A before anything else is read (0 A needs only the DAC's offset).
        let (dac, dac_path, _) = open_dac_at_zero(&dev, &self.cfg.current_channel)?;
        let pch = &self.cfg.position_channel;
        let cch = &self.cfg.current_channel;
        let adc_path = dev.join(format!("in_{pch}_raw"));
        let adc = File::open(&adc_path)
            .map_err(|e| DaqError(format!("iio: cannot open {}: {e}", adc_path.display())))?;
        let adc_scale = channel_scale(&dev, "in", pch)?;
        let dac_scale = channel_scale(&dev, "out", cch)?;
        // The first reading must parse: a tree that cannot be read is refused now.
        let mut buf = [0u8; RAW_MAX];
        let n = adc
            .read_at(&mut buf, 0)
            .map_err(|e| DaqError(format!("iio: cannot read {}: {e}", adc_path.display())))?;
        if parse_raw(&buf[..n]).is_none() {
            return Err(DaqError(format!(
                "iio: {} holds `{}`, not an integer",
                adc_path.display(),
                String::from_utf8_lossy(&buf[..n]).trim()
            )));
        }
        let truncate = !is_sysfs(&dac);
        self.open = Some(Open {
            adc,
            dac,
            adc_scale,
            dac_scale,
            truncate,
            last_len: usize::MAX,
            _claim: claim,
        });
        self.write_code(0.0).map_err(|f| {
            DaqError(format!(
                "iio: cannot write 0 A to {}: {f}",
                dac_path.display()
            ))
        })
    }

    fn read(&mut self) -> Result<f64, DaqFault> {
        let Some(o) = self.open.as_ref() else {
            self.counters.faults += 1;
            return Err(DaqFault::Disconnected);
        };
        let mut buf = [0u8; RAW_MAX];
        let result = if vanished(&o.adc) {
            Err(DaqFault::Disconnected)
        } else {
            match o.adc.read_at(&mut buf, 0) {
                Ok(n) if n < RAW_MAX => parse_raw(&buf[..n]).ok_or(DaqFault::Parse),
                Ok(_) => Err(DaqFault::Parse),
                Err(e) => Err(errno_fault(&e)),
            }
        };
        match result {
            Ok(raw) => Ok(self.position(o.adc_scale, raw)),
            Err(f) => {
                self.counters.faults += 1;
                if f == DaqFault::Parse {
                    self.counters.parse_errors += 1;
                }
                Err(f)
            }
        }
    }

    fn write(&mut self, current: f64) -> Result<(), DaqFault> {
        self.write_code(current).inspect_err(|_| {
            self.counters.faults += 1;
        })
    }

    fn safe(&mut self) {
        let _ = self.write_code(0.0);
    }

    fn stop(&mut self) {
        if self.open.is_some() {
            let _ = self.write_code(0.0);
            self.open = None;
        }
    }

    fn counters(&self) -> DaqCounters {
        self.counters
    }

    fn emergency_zero(&self) -> Option<EmergencyZero> {
        let o = self.open.as_ref()?;
        let fd = crate::rt::guard::dup_for_emergency(&o.dac).ok()?;
        let mut buf = [0u8; RAW_MAX];
        let len = format_raw(self.dac_code(o.dac_scale, 0.0), &mut buf);
        Some(EmergencyZero {
            fd,
            bytes: buf[..len].to_vec(),
        })
    }
}

impl Drop for IioDaq {
    fn drop(&mut self) {
        self.stop();
    }
}
