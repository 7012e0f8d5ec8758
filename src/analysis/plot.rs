//! Figures of a recorded run (`msmctl replay --plot`), drawn with
//! plotters as PNG or SVG: (a) reference, position and filtered position over
//! time, (b) the error over time, (c) the current and its parts u_ff, u_pi, (d) the
//! current–position loop (the seed's hysteresis figure, docs/control.md §2).
//!
//! [`PlotData`] decimates while streaming, in constant memory: the time series
//! keep min/max per bucket (at least one bucket per pixel column; buckets merge
//! pairwise when the log outgrows them, so the length need not be known in
//! advance), the loop is a density grid over the configured current and position
//! ranges (docs/config.md `[control]` limits).
//!
//! Text needs a TrueType font at run time (plotters' `ab_glyph` loads no system
//! fonts): DejaVu Sans from Debian's `fonts-dejavu-core`, or the file named by
//! [`FONT_ENV`].

use crate::config::Config;
use crate::control::Mode;
use crate::sample::Sample;
use anyhow::{anyhow, bail, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Environment variable naming a TTF/OTF file to draw the text with.
pub const FONT_ENV: &str = "MSMD_PLOT_FONT";

/// Where DejaVu Sans is looked for (Debian/Ubuntu `fonts-dejavu-core`, Arch, Fedora).
pub const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
];

/// Cells of the current–position density grid.
const GRID_W: usize = 320;
const GRID_H: usize = 240;

/// Series kept per bucket.
const N: usize = 9;
const REFERENCE: usize = 0;
const POSITION: usize = 1;
const FILTERED: usize = 2;
const TRACKING: usize = 3;
const PI_ERROR: usize = 4;
const U_FF: usize = 5;
const U_PI: usize = 6;
const CURRENT: usize = 7;
const CURRENT_REFERENCE: usize = 8;

#[derive(Debug, Clone, Copy)]
struct Bucket {
    t0: f64,
    t1: f64,
    n: u64,
    min: [f32; N],
    max: [f32; N],
}

impl Bucket {
    fn new(t: f64) -> Self {
        Self {
            t0: t,
            t1: t,
            n: 0,
            min: [f32::INFINITY; N],
            max: [f32::NEG_INFINITY; N],
        }
    }

    fn add(&mut self, i: usize, v: f32) {
        if v.is_finite() {
            self.min[i] = self.min[i].min(v);
            self.max[i] = self.max[i].max(v);
        }
    }

    fn has(&self, i: usize) -> bool {
        self.min[i] <= self.max[i]
    }

    fn merge(a: &Bucket, b: &Bucket) -> Bucket {
        let mut m = *a;
        m.t1 = b.t1;
        m.n += b.n;
        for i in 0..N {
            m.min[i] = a.min[i].min(b.min[i]);
            m.max[i] = a.max[i].max(b.max[i]);
        }
        m
    }
}

/// The streaming, decimated content of the figures.
pub struct PlotData {
    buckets: Vec<Bucket>,
    open: Option<Bucket>,
    capacity: usize,
    per_bucket: u64,
    grid: Vec<u32>,
    current_range: (f64, f64),
    position_range: (f64, f64),
    outside: u64,
    samples: u64,
    ts: f64,
}

impl PlotData {
    /// `columns`: the time resolution wanted (the plot's width in pixels is
    /// plenty); at least 16. Memory stays fixed whatever the length of the log.
    pub fn new(cfg: &Config, columns: usize) -> Result<Self> {
        if columns < 16 {
            bail!("a plot needs at least 16 columns, got {columns}");
        }
        let c = &cfg.control;
        let span = c.position_max - c.position_min;
        Ok(Self {
            buckets: Vec::with_capacity(2 * columns),
            open: None,
            capacity: 2 * columns,
            per_bucket: 1,
            grid: vec![0; GRID_W * GRID_H],
            current_range: (0.0, c.current_max),
            position_range: (c.position_min - 0.1 * span, c.position_max + 0.1 * span),
            outside: 0,
            samples: 0,
            ts: cfg.period_s(),
        })
    }

    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Samples of the loop outside the configured current and position ranges.
    pub fn outside_loop(&self) -> u64 {
        self.outside
    }

    /// Buckets held: between `columns` and `2·columns` once the log is long enough.
    pub fn buckets(&self) -> usize {
        self.buckets.len() + usize::from(self.open.is_some())
    }

    pub fn push(&mut self, s: &Sample) {
        self.samples += 1;
        let b = self.open.get_or_insert_with(|| Bucket::new(s.t));
        b.t1 = s.t;
        b.n += 1;
        let position_mode = Mode::from_u8(s.mode).is_some_and(Mode::is_position);
        if position_mode {
            b.add(REFERENCE, s.reference);
            b.add(TRACKING, s.reference - s.position);
            b.add(PI_ERROR, s.error);
        } else if s.mode == Mode::Current as u8 {
            b.add(CURRENT_REFERENCE, s.reference);
        }
        b.add(POSITION, s.position);
        b.add(FILTERED, s.position_filtered);
        b.add(U_FF, s.u_ff);
        b.add(U_PI, s.u_pi);
        b.add(CURRENT, s.current);
        if b.n == self.per_bucket {
            let done = *b;
            self.open = None;
            self.buckets.push(done);
            if self.buckets.len() == self.capacity {
                for k in 0..self.capacity / 2 {
                    self.buckets[k] = Bucket::merge(&self.buckets[2 * k], &self.buckets[2 * k + 1]);
                }
                self.buckets.truncate(self.capacity / 2);
                self.per_bucket *= 2;
            }
        }
        let (i0, i1) = self.current_range;
        let (x0, x1) = self.position_range;
        let ci = (s.current as f64 - i0) / (i1 - i0) * GRID_W as f64;
        let cx = (s.position as f64 - x0) / (x1 - x0) * GRID_H as f64;
        // Inclusive at the top: the current limit itself is in the last cell.
        if (0.0..=GRID_W as f64).contains(&ci) && (0.0..=GRID_H as f64).contains(&cx) {
            let (ci, cx) = ((ci as usize).min(GRID_W - 1), (cx as usize).min(GRID_H - 1));
            let cell = &mut self.grid[cx * GRID_W + ci];
            *cell = cell.saturating_add(1);
        } else {
            self.outside += 1;
        }
    }

    fn all_buckets(&self) -> impl Iterator<Item = &Bucket> {
        self.buckets.iter().chain(self.open.iter())
    }

    /// Lowest and highest value of the series over the run.
    fn range(&self, series: &[usize]) -> Option<(f64, f64)> {
        let mut lo = f32::INFINITY;
        let mut hi = f32::NEG_INFINITY;
        for b in self.all_buckets() {
            for &i in series {
                if b.has(i) {
                    lo = lo.min(b.min[i]);
                    hi = hi.max(b.max[i]);
                }
            }
        }
        (lo <= hi).then_some((lo as f64, hi as f64))
    }

    /// The min/max envelope of one series as polylines (a break where the series
    /// is absent, e.g. outside position modes), scaled by `k`.
    fn envelope(&self, i: usize, k: f64) -> Vec<Vec<(f64, f64)>> {
        let mut runs = Vec::new();
        let mut run: Vec<(f64, f64)> = Vec::new();
        for (j, b) in self.all_buckets().enumerate() {
            if !b.has(i) {
                if !run.is_empty() {
                    runs.push(std::mem::take(&mut run));
                }
                continue;
            }
            let t = 0.5 * (b.t0 + b.t1);
            let (lo, hi) = (b.min[i] as f64 * k, b.max[i] as f64 * k);
            if j % 2 == 0 {
                run.extend([(t, lo), (t, hi)]);
            } else {
                run.extend([(t, hi), (t, lo)]);
            }
        }
        if !run.is_empty() {
            runs.push(run);
        }
        runs
    }
}

/// Size and title of the figure.
#[derive(Debug, Clone)]
pub struct PlotOptions {
    pub width: u32,
    pub height: u32,
    pub title: String,
}

impl Default for PlotOptions {
    fn default() -> Self {
        Self {
            width: 1600,
            height: 1000,
            title: String::new(),
        }
    }
}

/// The image format, from the file name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Png,
    Svg,
}

impl Format {
    pub fn of(path: &Path) -> Result<Format> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            Some("png") => Ok(Format::Png),
            Some("svg") => Ok(Format::Svg),
            _ => bail!("plot file `{}` must end in .png or .svg", path.display()),
        }
    }
}

static FONT: OnceLock<Result<PathBuf, String>> = OnceLock::new();

/// Register the font once; the error says what to install or set.
pub fn ensure_font() -> Result<PathBuf> {
    FONT.get_or_init(|| {
        let path = match std::env::var_os(FONT_ENV) {
            Some(p) => PathBuf::from(p),
            None => FONT_PATHS
                .iter()
                .map(PathBuf::from)
                .find(|p| p.is_file())
                .ok_or_else(|| {
                    format!(
                        "no font to draw the plot's text: install DejaVu Sans (Debian: apt-get install \
                         fonts-dejavu-core) or set {FONT_ENV} to a .ttf file (looked in {})",
                        FONT_PATHS.join(", ")
                    )
                })?,
        };
        let bytes = std::fs::read(&path)
            .map_err(|e| format!("cannot read the plot font {}: {e}", path.display()))?;
        // plotters keeps fonts for the life of the process: leaked once, by design.
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("{} is not a TrueType/OpenType font", path.display()))?;
        Ok(path)
    })
    .clone()
    .map_err(|e| anyhow!(e))
}

/// Draw the four panels of `data` to `out` (`.png` or `.svg`).
pub fn render(data: &PlotData, out: &Path, opts: &PlotOptions) -> Result<()> {
    let format = Format::of(out)?;
    if data.samples == 0 {
        bail!("no samples to plot");
    }
    if opts.width < 400 || opts.height < 300 {
        bail!(
            "plot size {}x{} is too small (at least 400x300)",
            opts.width,
            opts.height
        );
    }
    ensure_font()?;
    let size = (opts.width, opts.height);
    let context = || format!("drawing {}", out.display());
    match format {
        Format::Png => {
            let root = BitMapBackend::new(out, size).into_drawing_area();
            draw(&root, data, opts).with_context(context)?;
            root.present().with_context(context)?;
        }
        Format::Svg => {
            let root = SVGBackend::new(out, size).into_drawing_area();
            draw(&root, data, opts).with_context(context)?;
            root.present().with_context(context)?;
        }
    }
    Ok(())
}

fn padded((lo, hi): (f64, f64)) -> (f64, f64) {
    let span = hi - lo;
    if span > 0.0 {
        (lo - 0.05 * span, hi + 0.05 * span)
    } else {
        let d = if lo != 0.0 { lo.abs() * 0.1 } else { 1.0 };
        (lo - d, hi + d)
    }
}

/// A time-series panel: the listed series (index, label, colour, scale).
fn time_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    data: &PlotData,
    caption: &str,
    y_desc: &str,
    series: &[(usize, &str, RGBColor, f64)],
    t_range: (f64, f64),
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    // Series absent or identically zero (u_ff and u_pi in current mode) are left out.
    let present: Vec<&(usize, &str, RGBColor, f64)> = series
        .iter()
        .filter(|(i, ..)| data.range(&[*i]).is_some_and(|r| r != (0.0, 0.0)))
        .collect();
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for (i, _, _, k) in &present {
        if let Some((a, b)) = data.range(&[*i]) {
            lo = lo.min(a * k).min(b * k);
            hi = hi.max(a * k).max(b * k);
        }
    }
    let (y0, y1) = if present.is_empty() {
        (-1.0, 1.0)
    } else {
        padded((lo, hi))
    };
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(32)
        .y_label_area_size(64)
        .build_cartesian_2d(t_range.0..t_range.1, y0..y1)?;
    chart
        .configure_mesh()
        .x_desc("t (s)")
        .y_desc(y_desc)
        .label_style(("sans-serif", 13))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()?;
    for &&(i, label, color, k) in &present {
        let style = ShapeStyle::from(&color).stroke_width(1);
        let mut first = true;
        for run in data.envelope(i, k) {
            let drawn = chart.draw_series(LineSeries::new(run, style))?;
            if first {
                drawn
                    .label(label)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], style));
                first = false;
            }
        }
    }
    if !present.is_empty() {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font(("sans-serif", 13))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()?;
    } else {
        area.draw_text(
            "(no samples in a position mode)",
            &("sans-serif", 14).into_text_style(area),
            (80, 60),
        )?;
    }
    Ok(())
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    data: &PlotData,
    opts: &PlotOptions,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let root = if opts.title.is_empty() {
        root.clone()
    } else {
        root.titled(&opts.title, ("sans-serif", 22))?
    };
    let (left, right) = root.split_horizontally(opts.width * 60 / 100);
    let rows = left.split_evenly((3, 1));
    let first = data.all_buckets().next().map_or(0.0, |b| b.t0);
    let last = data.all_buckets().last().map_or(1.0, |b| b.t1) + data.ts;
    let t_range = (first, last.max(first + data.ts));
    let um = 1e6;
    time_panel(
        &rows[0],
        data,
        "(a) reference and position",
        "position (um)",
        &[
            (POSITION, "position", RGBColor(150, 190, 235), um),
            (FILTERED, "position filtered", RGBColor(20, 70, 170), um),
            (REFERENCE, "reference", BLACK, um),
        ],
        t_range,
    )?;
    time_panel(
        &rows[1],
        data,
        "(b) error",
        "error (um)",
        &[
            (
                TRACKING,
                "reference - position",
                RGBColor(240, 160, 150),
                um,
            ),
            (PI_ERROR, "PI error e", RGBColor(170, 20, 20), um),
        ],
        t_range,
    )?;
    time_panel(
        &rows[2],
        data,
        "(c) current",
        "current (A)",
        &[
            (U_FF, "u_ff", RGBColor(30, 140, 60), 1.0),
            (U_PI, "u_pi", RGBColor(230, 130, 20), 1.0),
            (
                CURRENT_REFERENCE,
                "reference (current mode)",
                RGBColor(150, 150, 150),
                1.0,
            ),
            (CURRENT, "current", BLACK, 1.0),
        ],
        t_range,
    )?;
    loop_panel(&right, data)
}

/// (d) the current–position loop as a density map (darker = more samples).
fn loop_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, data: &PlotData) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let (i0, i1) = data.current_range;
    let (x0, x1) = (data.position_range.0 * 1e6, data.position_range.1 * 1e6);
    let caption = if data.outside > 0 {
        format!(
            "(d) current-position loop ({} samples outside)",
            data.outside
        )
    } else {
        "(d) current-position loop".to_string()
    };
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(64)
        .build_cartesian_2d(i0..i1, x0..x1)?;
    chart
        .configure_mesh()
        .x_desc("current (A)")
        .y_desc("position (um)")
        .label_style(("sans-serif", 13))
        .light_line_style(RGBColor(235, 235, 235))
        .draw()?;
    let peak = data.grid.iter().copied().max().unwrap_or(0);
    if peak == 0 {
        return Ok(());
    }
    let (di, dx) = ((i1 - i0) / GRID_W as f64, (x1 - x0) / GRID_H as f64);
    let scale = (peak as f64 + 1.0).ln();
    let cells = data
        .grid
        .iter()
        .enumerate()
        .filter(|(_, &n)| n > 0)
        .map(|(k, &n)| {
            let (cx, ci) = (k / GRID_W, k % GRID_W);
            // Logarithmic density: a single sample is visible, dwell points dark.
            let d = 0.35 + 0.65 * (n as f64 + 1.0).ln() / scale;
            let c = |light: f64, dark: f64| (light + (dark - light) * d) as u8;
            let color = RGBColor(c(200.0, 10.0), c(215.0, 40.0), c(245.0, 120.0));
            let a = (i0 + ci as f64 * di, x0 + cx as f64 * dx);
            Rectangle::new([a, (a.0 + di, a.1 + dx)], color.filled())
        });
    chart.draw_series(cells)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(seq: u64) -> Sample {
        let t = seq as f64 / 2000.0;
        Sample {
            seq,
            t,
            mode: Mode::TwoDof as u8,
            reference: 2e-4,
            position: (2e-4 + 1e-4 * (t * 3.0).sin()) as f32,
            current: 2.5,
            ..Default::default()
        }
    }

    #[test]
    fn buckets_stay_bounded_and_keep_the_extremes() {
        let cfg = Config::default();
        let mut p = PlotData::new(&cfg, 100).unwrap();
        let mut hi = f32::NEG_INFINITY;
        for k in 0..1_000_003u64 {
            let mut s = sample(k);
            if k == 777_777 {
                s.position = 4e-4;
            }
            hi = hi.max(s.position);
            p.push(&s);
            assert!(p.buckets() <= 201);
        }
        assert!(p.buckets() >= 100, "{}", p.buckets());
        let (_, top) = p.range(&[POSITION]).unwrap();
        assert_eq!(top as f32, hi);
        let n: u64 = p.all_buckets().map(|b| b.n).sum();
        assert_eq!(n, 1_000_003);
        // Reference only exists in position modes: a current-mode stretch breaks it.
        let mut q = PlotData::new(&cfg, 16).unwrap();
        for k in 0..100 {
            let mut s = sample(k);
            if (40..60).contains(&k) {
                s.mode = Mode::Current as u8;
            }
            q.push(&s);
        }
        assert_eq!(q.envelope(REFERENCE, 1.0).len(), 2);
        assert_eq!(q.envelope(CURRENT_REFERENCE, 1.0).len(), 1);
    }

    #[test]
    fn the_loop_grid_counts_every_sample_once() {
        let cfg = Config::default();
        let mut p = PlotData::new(&cfg, 16).unwrap();
        for k in 0..1000 {
            p.push(&sample(k));
        }
        let mut s = sample(1000);
        s.current = 7.0;
        p.push(&s);
        let inside: u64 = p.grid.iter().map(|&n| n as u64).sum();
        assert_eq!(inside, 1000);
        assert_eq!(p.outside_loop(), 1);
    }

    #[test]
    fn bad_outputs_are_refused_by_name() {
        let e = Format::of(Path::new("fig.jpg")).unwrap_err().to_string();
        assert!(e.contains("fig.jpg") && e.contains(".png"), "{e}");
        assert_eq!(Format::of(Path::new("a/FIG.SVG")).unwrap(), Format::Svg);
        let cfg = Config::default();
        let p = PlotData::new(&cfg, 16).unwrap();
        let e = render(&p, Path::new("x.png"), &PlotOptions::default()).unwrap_err();
        assert!(e.to_string().contains("no samples"), "{e}");
        assert!(PlotData::new(&cfg, 3).is_err());
    }
}
