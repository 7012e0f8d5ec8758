//! `msmctl replay FILE...` (docs/cli.md): per-segment metrics and
//! run totals from MCAP logs, `--csv` export of chosen fields, `--plot` figures,
//! `--resim` (bit-exact re-run of the controller on the logged positions) and
//! `--config OTHER` (the logged commands on the mock rig with other settings).
//! Each file is streamed once, feeding every requested output in the same pass.

use crate::analysis::metrics::{self, SegmentMetrics};
use crate::analysis::plot::{self, PlotData, PlotOptions};
use crate::analysis::replay::{self, CsvWriter, Field, ParquetWriter, ReplayReport, Summarizer};
use crate::analysis::resim::{self, Rerun, ResimReport, Resimulator};
use crate::cli::units::{parse, Quantity};
use crate::config::Config;
use crate::control::trajectory::TrajectoryPoints;
use crate::log::open::OpenedLog;
use crate::log::schema::event_seq;
use crate::sample::{LoopEvent, Sample};
use crate::sim::NullSink;
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde::Serialize;
use std::io::{BufWriter, IsTerminal};
use std::path::{Path, PathBuf};

/// Arguments of `msmctl replay`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// MCAP logs written by msmd or `msmctl simulate`; several give a comparison table.
    #[arg(required = true, value_name = "FILE")]
    pub files: Vec<PathBuf>,
    /// Metrics start this long into each segment (e.g. 500ms, 1s).
    #[arg(long, default_value = "1s")]
    pub settle: String,
    /// Export the samples as CSV (one input file).
    #[arg(long, value_name = "OUT")]
    pub csv: Option<PathBuf>,
    /// Comma-separated sample fields for --csv (default: all but the timing fields).
    #[arg(long, requires = "csv", value_name = "LIST")]
    pub fields: Option<String>,
    /// Export every sample, with its segment number and label, as zstd-compressed
    /// Parquet; several files (or a directory of logs) go to one file with a `run` column.
    #[arg(long, value_name = "OUT")]
    pub parquet: Option<PathBuf>,
    /// Draw the figures to OUT.png or OUT.svg (one input file).
    #[arg(long, value_name = "OUT")]
    pub plot: Option<PathBuf>,
    /// The figure from this log time on (as the table's `start`, e.g. 15s).
    #[arg(long, requires = "plot", value_name = "TIME")]
    pub from: Option<String>,
    /// The figure up to this log time.
    #[arg(long, requires = "plot", value_name = "TIME")]
    pub to: Option<String>,
    /// The figure of one segment, numbered as in the table.
    #[arg(long, requires = "plot", conflicts_with_all = ["from", "to"], value_name = "N")]
    pub segment: Option<usize>,
    /// Re-run the controller on the logged positions; fails unless bit-identical.
    #[arg(long)]
    pub resim: bool,
    /// Run the logged commands on the mock rig with this config and compare.
    #[arg(long, value_name = "OTHER")]
    pub config: Option<PathBuf>,
    /// Print the reports as JSON.
    #[arg(long)]
    pub json: bool,
}

/// What to produce from one log, checked before any file is read.
#[derive(Debug, Clone)]
pub struct Options {
    pub settle_s: f64,
    pub csv: Option<(PathBuf, Vec<Field>)>,
    pub plot: Option<PathBuf>,
    /// The figure's window and settings (checked up front).
    pub plot_options: PlotOptions,
    /// `--parquet OUT`.
    pub parquet: Option<PathBuf>,
    pub resim: bool,
    /// `--config OTHER`: its name and the config.
    pub other: Option<(String, Config)>,
}

impl Options {
    pub fn from_args(a: &Args) -> Result<Self> {
        let settle_s =
            parse(&a.settle, Quantity::Duration).map_err(|e| anyhow::anyhow!("--settle: {e}"))?;
        if settle_s < 0.0 {
            bail!("--settle {} must not be negative", a.settle);
        }
        if a.files.len() > 1 && (a.csv.is_some() || a.plot.is_some()) {
            bail!(
                "--csv and --plot take one input file, got {}",
                a.files.len()
            );
        }
        let csv = match &a.csv {
            Some(p) => {
                let fields = match &a.fields {
                    Some(list) => Field::parse_list(list)?,
                    None => Field::defaults(),
                };
                Some((p.clone(), fields))
            }
            None => None,
        };
        if let Some(p) = &a.plot {
            plot::Format::of(p)?;
        }
        let time = |name: &str, v: &Option<String>| -> Result<Option<f64>> {
            v.as_deref()
                .map(|t| parse(t, Quantity::Duration).map_err(|e| anyhow::anyhow!("{name}: {e}")))
                .transpose()
        };
        let plot_options = PlotOptions {
            from: time("--from", &a.from)?,
            to: time("--to", &a.to)?,
            segment: a.segment,
            settle_s,
            ..Default::default()
        };
        plot_options.check()?;
        let other = match &a.config {
            Some(p) => Some((
                p.display().to_string(),
                Config::load(p).with_context(|| format!("--config {}", p.display()))?,
            )),
            None => None,
        };
        Ok(Self {
            settle_s,
            csv,
            plot: a.plot.clone(),
            plot_options,
            parquet: a.parquet.clone(),
            resim: a.resim,
            other,
        })
    }
}

/// Everything `replay` found in one log.
#[derive(Debug, Clone, Serialize)]
pub struct FileReport {
    pub file: String,
    pub replay: ReplayReport,
    /// Which hysteresis model ran when (docs/mcap.md `/msm/model`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub models: Vec<replay::ModelLine>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub resim: Option<ResimReport>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub other: Option<OtherRun>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub csv: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub plot: Option<PathBuf>,
    /// The learning-curve figure beside `plot`, when the log has a periodic segment.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub learning_plot: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub parquet: Option<PathBuf>,
}

/// `--config OTHER`: the logged commands re-run on the mock rig with OTHER.
#[derive(Debug, Clone, Serialize)]
pub struct OtherRun {
    pub config: String,
    pub rerun: Rerun,
}

/// The log at `path` opened for analysis ([`crate::log::open::open_log`]); what the reader
/// noticed about the file goes to stderr.
pub fn open_log(path: &Path) -> Result<OpenedLog> {
    let log = crate::log::open::open_log(path)?;
    if let Some(w) = &log.warning {
        eprintln!("msmctl: {w}");
    }
    Ok(log)
}

/// Samples between progress updates.
const PROGRESS_EVERY: u64 = 1 << 14;

/// One pass over a log's samples feeding the summary and every requested output.
// The log's parts (config, events, trajectory tables, samples) and the outputs; a
// struct for them would only be unpacked again here.
#[allow(clippy::too_many_arguments)]
pub fn process(
    name: &str,
    cfg: &Config,
    events: &[LoopEvent],
    trajectories: &[(u64, TrajectoryPoints)],
    samples: impl Iterator<Item = Result<Sample>>,
    opts: &Options,
    progress: &ProgressBar,
    parquet: Option<&mut ParquetWriter>,
) -> Result<FileReport> {
    process_with_models(
        name,
        cfg,
        events,
        trajectories,
        &[],
        samples,
        opts,
        progress,
        parquet,
    )
}

/// [`process`] of a log with its `/msm/model` messages: a line per model, and the
/// re-simulation swaps them where they ran.
#[allow(clippy::too_many_arguments)]
pub fn process_with_models(
    name: &str,
    cfg: &Config,
    events: &[LoopEvent],
    trajectories: &[(u64, TrajectoryPoints)],
    models: &[crate::model::ModelRecord],
    samples: impl Iterator<Item = Result<Sample>>,
    opts: &Options,
    progress: &ProgressBar,
    mut parquet: Option<&mut ParquetWriter>,
) -> Result<FileReport> {
    let mut summary = Summarizer::new(events, cfg, opts.settle_s)?;
    let mut resim = if opts.resim {
        Some(
            Resimulator::new(events, cfg)?
                .with_trajectories(trajectories)
                .with_models(models)
                .with_context(|| name.to_string())?,
        )
    } else {
        None
    };
    let mut csv = match &opts.csv {
        Some((path, fields)) => {
            let f = create_new(path)?;
            Some(CsvWriter::new(BufWriter::new(f), fields.clone())?)
        }
        None => None,
    };
    let mut figure = match &opts.plot {
        Some(_) => Some(PlotData::for_log(cfg, events, &opts.plot_options)?),
        None => None,
    };
    for (i, s) in samples.enumerate() {
        let s = s.with_context(|| format!("{name}: reading sample {}", i + 1))?;
        summary.push(&s).with_context(|| name.to_string())?;
        if let Some(r) = resim.as_mut() {
            r.push(&s).with_context(|| name.to_string())?;
        }
        if let Some(w) = csv.as_mut() {
            w.push(&s)
                .with_context(|| format!("writing {}", opts.csv.as_ref().unwrap().0.display()))?;
        }
        if let Some(p) = figure.as_mut() {
            p.push(&s);
        }
        if let Some(w) = parquet.as_deref_mut() {
            w.push(&s, summary.segment())
                .with_context(|| format!("writing {}", opts.parquet.as_ref().unwrap().display()))?;
        }
        if (i as u64 + 1) % PROGRESS_EVERY == 0 {
            progress.inc(PROGRESS_EVERY);
        }
    }
    progress.finish_and_clear();
    if let Some(w) = csv {
        w.finish()?;
    }
    let report = summary.finish();
    let mut learning_plot = None;
    if let (Some(p), Some(out)) = (figure, &opts.plot) {
        let t = &report.totals;
        let title = format!(
            "{name}: {:.1} s, {} samples, {} segments",
            t.duration_s,
            t.samples,
            report.segments.len()
        );
        let figure_opts = PlotOptions {
            title,
            ..opts.plot_options.clone()
        };
        plot::render(&p, out, &figure_opts)?;
        let mut curves = plot::learning_curves(&report.segments, events, report.rate_hz);
        if let Some(n) = opts.plot_options.segment {
            curves.retain(|c| c.segment == n);
        }
        if !curves.is_empty() {
            let path = plot::learning_path(out);
            plot::render_learning(&curves, &path, &figure_opts)?;
            learning_plot = Some(path);
        }
    }
    let other = match &opts.other {
        Some((other_name, other_cfg)) => {
            let cycles = report.totals.last_seq.map_or(0, |l| l + 1);
            let r = resim::rerun_played(
                events,
                trajectories,
                cfg.loop_.rate_hz,
                cycles,
                other_cfg,
                opts.settle_s,
                &mut NullSink,
            )
            .with_context(|| format!("{name}: re-running with {other_name}"))?;
            Some(OtherRun {
                config: other_name.clone(),
                rerun: r,
            })
        }
        None => None,
    };
    Ok(FileReport {
        file: name.to_string(),
        models: replay::model_lines(models, cfg.loop_.rate_hz),
        replay: report,
        resim: resim.map(Resimulator::finish),
        other,
        csv: opts.csv.as_ref().map(|(p, _)| p.clone()),
        plot: opts.plot.clone(),
        learning_plot,
        parquet: opts.parquet.clone(),
    })
}

/// Outputs are never overwritten.
fn create_new(path: &Path) -> Result<std::fs::File> {
    std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .with_context(|| format!("cannot create {} (it must not exist yet)", path.display()))
}

/// The text report of one log.
pub fn text(r: &FileReport) -> String {
    let mut s = format!(
        "{} ({} Hz, metrics from {} s into each segment)\n",
        r.file, r.replay.rate_hz, r.replay.settle_s
    );
    s += &metrics::table(&r.replay.segments);
    s += &metrics::truth_and_curves(&r.replay.segments);
    s += &replay::totals_text(&r.replay.totals);
    s += &replay::models_text(&r.models);
    if let Some(x) = &r.resim {
        s += &x.text();
        s.push('\n');
    }
    if let Some(o) = &r.other {
        s += &format!(
            "the logged commands on the mock rig with {} ({} refused there, {} gains commands left out):\n",
            o.config, o.rerun.dropped_commands, o.rerun.gains_skipped
        );
        s += &replay::side_by_side("logged", &r.replay.segments, &o.config, &o.rerun.metrics);
        s += &metrics::notes(&o.rerun.metrics);
    }
    if let Some(p) = &r.csv {
        s += &format!("csv: {}\n", p.display());
    }
    if let Some(p) = &r.plot {
        s += &format!("plot: {}\n", p.display());
    }
    if let Some(p) = &r.learning_plot {
        s += &format!("learning curve plot: {}\n", p.display());
    }
    if let Some(p) = &r.parquet {
        s += &format!("parquet: {}\n", p.display());
    }
    s
}

/// A progress bar on stderr when it is a terminal, sized from the run's last
/// event (the loop's `stopped` cycle) when there is one.
fn progress_for(events: &[LoopEvent]) -> ProgressBar {
    if !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let len = events
        .iter()
        .rev()
        .find(|e| matches!(e, LoopEvent::Stopped { .. }))
        .map(|e| event_seq(e) + 1);
    let bar = ProgressBar::with_draw_target(len, ProgressDrawTarget::stderr());
    let style = match len {
        Some(_) => ProgressStyle::with_template(
            "{msg} [{bar:40}] {human_pos}/{human_len} samples ({per_sec}, {eta})",
        ),
        None => ProgressStyle::with_template("{msg} {spinner} {human_pos} samples ({per_sec})"),
    };
    if let Ok(style) = style {
        bar.set_style(style.progress_chars("=> "));
    }
    bar
}

/// The logs named: files as given, a directory as its `*.mcap` files in name order.
pub fn expand_inputs(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut logs: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("reading the directory {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.is_file() && f.extension().is_some_and(|x| x == "mcap"))
                .collect();
            if logs.is_empty() {
                bail!("the directory {} holds no .mcap logs", p.display());
            }
            logs.sort();
            out.extend(logs);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

pub fn run(args: Args) -> Result<()> {
    let opts = Options::from_args(&args)?;
    let files = expand_inputs(&args.files)?;
    if files.len() > 1 && (opts.csv.is_some() || opts.plot.is_some()) {
        bail!("--csv and --plot take one input file, got {}", files.len());
    }
    let mut parquet = match &opts.parquet {
        Some(p) => Some(ParquetWriter::new(create_new(p)?, files.len() > 1)?),
        None => None,
    };
    let mut reports = Vec::with_capacity(files.len());
    let all = (|| -> Result<()> {
        for path in &files {
            let OpenedLog {
                config: cfg,
                events,
                trajectories,
                models,
                samples,
                ..
            } = open_log(path)?;
            let samples = samples.map(|s| s.map_err(anyhow::Error::from));
            let name = path.display().to_string();
            if let Some(w) = parquet.as_mut() {
                w.set_run(&name);
            }
            let progress = progress_for(&events);
            progress.set_message(name.clone());
            reports.push(process_with_models(
                &name,
                &cfg,
                &events,
                &trajectories,
                &models,
                samples,
                &opts,
                &progress,
                parquet.as_mut(),
            )?);
        }
        if let Some(w) = parquet.take() {
            w.finish()?;
        }
        Ok(())
    })();
    if let Err(e) = all {
        // A half-written export is ours to remove; nothing else was changed.
        if let Some(p) = &opts.parquet {
            drop(parquet);
            let _ = std::fs::remove_file(p);
        }
        return Err(e);
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&reports)?);
    } else {
        for r in &reports {
            println!("{}", text(r));
        }
        if reports.len() > 1 {
            let runs: Vec<(&str, &[SegmentMetrics])> = reports
                .iter()
                .map(|r| (r.file.as_str(), r.replay.segments.as_slice()))
                .collect();
            println!("{}", replay::comparison_table(&runs));
        }
    }
    let failed: Vec<String> = reports
        .iter()
        .filter_map(|r| {
            r.resim
                .as_ref()
                .filter(|x| !x.is_exact())
                .map(|x| format!("{}: {}", r.file, x.text()))
        })
        .collect();
    if !failed.is_empty() {
        bail!(
            "the re-simulation is not bit-identical:\n{}",
            failed.join("\n")
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::reference_text::parse_reference;
    use crate::control::Mode;
    use crate::sim::{self, Plan, Sink};

    fn args(line: &[&str]) -> Result<Args> {
        let mut v = vec!["replay"];
        v.extend_from_slice(line);
        Ok(crate::cli::parse_args(&v)?)
    }

    #[derive(Default)]
    struct Collect(Vec<Sample>, Vec<LoopEvent>);
    impl Sink for Collect {
        fn sample(&mut self, s: &Sample) -> Result<(), crate::sim::SinkError> {
            self.0.push(*s);
            Ok(())
        }
        fn event(&mut self, e: &LoopEvent, _: u64) -> Result<(), crate::sim::SinkError> {
            self.1.push(*e);
            Ok(())
        }
    }

    #[test]
    fn arguments_are_checked_before_reading() {
        let o = Options::from_args(&args(&["a.mcap", "--settle", "250ms"]).unwrap()).unwrap();
        assert_eq!(o.settle_s, 0.25);
        assert!(o.csv.is_none() && !o.resim);
        let e = Options::from_args(
            &args(&["a.mcap", "--csv", "o.csv", "--fields", "seq,bogus"]).unwrap(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("`bogus`") && e.contains("valid: seq, t"), "{e}");
        let e = Options::from_args(&args(&["a.mcap", "b.mcap", "--plot", "o.png"]).unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("one input file"), "{e}");
        let e = Options::from_args(&args(&["a.mcap", "--plot", "o.gif"]).unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("o.gif"), "{e}");
        let e = Options::from_args(&args(&["a.mcap", "--settle", "3 apples"]).unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("--settle"), "{e}");
        let e = Options::from_args(&args(&["a.mcap", "--config", "/nonexistent/x.toml"]).unwrap())
            .unwrap_err();
        assert!(format!("{e:#}").contains("/nonexistent/x.toml"), "{e:#}");
        assert!(
            args(&["a.mcap", "--fields", "seq"]).is_err(),
            "--fields needs --csv"
        );
        assert!(args(&[]).is_err(), "a file is required");
    }

    #[test]
    fn a_file_that_is_not_a_log_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("some.mcap");
        std::fs::write(&path, b"definitely not an MCAP file").unwrap();
        let e = run(args(&[path.to_str().unwrap()]).unwrap()).unwrap_err();
        let e = format!("{e:#}");
        assert!(e.contains("some.mcap") && e.contains("MCAP"), "{e}");
        let missing = dir.path().join("missing.mcap");
        let e = format!(
            "{:#}",
            run(args(&[missing.to_str().unwrap()]).unwrap()).unwrap_err()
        );
        assert!(e.contains("missing.mcap"), "{e}");
    }

    #[test]
    fn one_pass_gives_metrics_csv_plot_resim_and_the_other_config() {
        let cfg = Config::default();
        let plan = Plan {
            mode: Mode::TwoDof,
            segments: vec![
                parse_reference("step:value=200um,for=1s").unwrap(),
                parse_reference("sine:offset=200um,amplitude=100um,frequency=2Hz,for=1s").unwrap(),
            ],
        };
        let mut log = Collect::default();
        let out = sim::run(&cfg, &plan, 0.25, &mut log).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let mut other = cfg.clone();
        other.control.kp *= 0.5;
        let opts = Options {
            settle_s: 0.25,
            csv: Some((
                dir.path().join("run.csv"),
                Field::parse_list("seq,current").unwrap(),
            )),
            plot: Some(dir.path().join("run.svg")),
            plot_options: PlotOptions::default(),
            parquet: None,
            resim: true,
            other: Some(("half-kp.toml".into(), other)),
        };
        let r = process(
            "run.mcap",
            &cfg,
            &log.1,
            &[],
            log.0.iter().copied().map(Ok),
            &opts,
            &ProgressBar::hidden(),
            None,
        )
        .unwrap();
        assert_eq!(
            serde_json::to_string(&r.replay.segments).unwrap(),
            serde_json::to_string(&out.metrics).unwrap()
        );
        assert!(r.resim.as_ref().unwrap().is_exact());
        let o = r.other.as_ref().unwrap();
        assert_eq!(o.rerun.samples, out.samples);
        assert_eq!(o.rerun.metrics.len(), out.metrics.len());
        let csv = std::fs::read_to_string(dir.path().join("run.csv")).unwrap();
        assert_eq!(csv.lines().count() as u64, out.samples + 1);
        let last = csv.lines().last().unwrap();
        assert_eq!(last, format!("{},0.0", out.samples - 1));
        assert!(std::fs::metadata(dir.path().join("run.svg")).unwrap().len() > 10_000);
        let t = text(&r);
        println!("{t}");
        assert!(t.contains("resim:") && t.contains("half-kp.toml"), "{t}");
        let j: serde_json::Value = serde_json::to_value(&r).unwrap();
        assert_eq!(j["replay"]["totals"]["samples"], out.samples);
        assert_eq!(j["other"]["config"], "half-kp.toml");
        // An existing output is never overwritten.
        let e = process(
            "run.mcap",
            &cfg,
            &log.1,
            &[],
            log.0.iter().copied().map(Ok),
            &opts,
            &ProgressBar::hidden(),
            None,
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("must not exist"), "{e:#}");
    }
}
