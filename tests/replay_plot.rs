//! `replay --plot`: PNG and SVG figures of logs written by the real `msmctl
//! simulate`, read back the way `msmctl replay` reads them, and checked as
//! images: size, ink in every panel, legends outside the plotting areas, the
//! robust error range, segment labels and the plot window. Set `REPLAY_PLOT_DIR`
//! to keep the figures for a look.

use msmd::analysis::plot::{self, Layout, PlotData, PlotOptions, Rect};
use msmd::analysis::replay::Summarizer;
use msmd::config::Config;
use msmd::control::{Command, Mode, Reference};
use msmd::log::open::{open_log, OpenedLog};
use msmd::sample::{LoopEvent, Sample};
use std::path::{Path, PathBuf};
use std::process::Command as Process;

struct Dir {
    _keep: Option<tempfile::TempDir>,
    path: PathBuf,
}

/// Where figures go: a temporary directory, or `REPLAY_PLOT_DIR`.
fn out_dir(name: &str) -> Dir {
    match std::env::var_os("REPLAY_PLOT_DIR") {
        Some(d) => {
            let path = PathBuf::from(d).join(name);
            let _ = std::fs::remove_dir_all(&path);
            std::fs::create_dir_all(&path).unwrap();
            Dir { _keep: None, path }
        }
        None => {
            let t = tempfile::tempdir().unwrap();
            let path = t.path().to_path_buf();
            Dir {
                _keep: Some(t),
                path,
            }
        }
    }
}

/// `msmctl simulate` as a process: the MCAP log it writes.
fn simulate(dir: &Path, name: &str, args: &[&str]) -> PathBuf {
    let out = dir.join(name);
    let status = Process::new(env!("CARGO_BIN_EXE_msmctl"))
        .arg("simulate")
        .args(args)
        .arg("--out")
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(status.success(), "msmctl simulate {args:?}: {status}");
    out
}

/// The seed's experiment: a 200 µm step for 3 s, then a 1 Hz sine for 5 s, in 2dof.
fn step_and_sine(dir: &Path) -> PathBuf {
    simulate(
        dir,
        "run.mcap",
        &[
            "--mode",
            "2dof",
            "-r",
            "step:value=200um,for=3s",
            "-r",
            "sine:offset=200um,amplitude=150um,frequency=1Hz,for=5s",
        ],
    )
}

/// The log's figure, streamed as `msmctl replay` streams it.
fn figure(log: &Path, opts: &PlotOptions, out: &Path) -> anyhow::Result<(PlotData, Layout)> {
    let OpenedLog {
        config: cfg,
        events,
        samples,
        ..
    } = open_log(log)?;
    let mut data = PlotData::for_log(&cfg, &events, opts)?;
    for s in samples {
        data.push(&s?);
    }
    let layout = plot::render(&data, out, opts)?;
    Ok((data, layout))
}

struct Image {
    w: u32,
    h: u32,
    rgb: Vec<u8>,
}

impl Image {
    fn read(path: &Path) -> Image {
        let mut decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
        decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        let channels = info.color_type.samples();
        assert!(channels >= 3, "{:?}", info.color_type);
        let rgb = buf[..info.buffer_size()]
            .chunks(channels)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect();
        Image {
            w: info.width,
            h: info.height,
            rgb,
        }
    }

    fn px(&self, x: i32, y: i32) -> [u8; 3] {
        let k = 3 * (y as usize * self.w as usize + x as usize);
        [self.rgb[k], self.rgb[k + 1], self.rgb[k + 2]]
    }

    /// Pixels of `r` (less `inset` on each side) darker or more saturated than
    /// the background, its shading and its grid: the drawn data.
    fn ink(&self, r: &Rect, inset: i32) -> usize {
        let mut n = 0;
        for y in r.y0 + inset..r.y1 - inset {
            for x in r.x0 + inset..r.x1 - inset {
                if self.px(x, y).iter().min().unwrap() < &200 {
                    n += 1;
                }
            }
        }
        n
    }

    /// Pixels of `r` that differ from `other`.
    fn differing(&self, other: &Image, r: &Rect) -> usize {
        let mut n = 0;
        for y in r.y0..r.y1 {
            for x in r.x0..r.x1 {
                if self.px(x, y) != other.px(x, y) {
                    n += 1;
                }
            }
        }
        n
    }
}

/// Nothing coloured just outside the plotting areas (where only the black axes,
/// ticks and text are): no line spills out of its panel.
fn assert_nothing_spills(img: &Image, layout: &Layout) {
    for (k, p) in layout.panels.iter().enumerate() {
        let bands = [
            (p.x0, p.y1 + 1, p.x1, p.y1 + 8),
            (p.x0, p.y0 - 6, p.x1, p.y0 - 1),
            (p.x0 - 8, p.y0, p.x0 - 1, p.y1),
            (p.x1 + 1, p.y0, p.x1 + 8, p.y1),
        ];
        for (x0, y0, x1, y1) in bands {
            for y in y0.max(0)..y1.min(img.h as i32) {
                for x in x0.max(0)..x1.min(img.w as i32) {
                    let c = img.px(x, y);
                    let (lo, hi) = (c.iter().min().unwrap(), c.iter().max().unwrap());
                    assert!(
                        hi - lo < 40,
                        "panel {k}: a coloured pixel {c:?} at ({x}, {y}), outside {p:?}"
                    );
                }
            }
        }
    }
}

fn area(r: &Rect) -> usize {
    ((r.x1 - r.x0) * (r.y1 - r.y0)) as usize
}

/// The text of every `<text>` element of an SVG.
fn svg_texts(svg: &str) -> Vec<String> {
    svg.split("<text")
        .skip(1)
        .filter_map(|t| {
            let body = &t[t.find('>')? + 1..];
            Some(body[..body.find("</text>")?].trim().to_string())
        })
        .collect()
}

#[test]
fn a_simulated_log_as_png_and_svg_ready_for_a_paper() {
    let dir = out_dir("paper");
    let log = step_and_sine(&dir.path);
    let opts = PlotOptions {
        title: "2dof: step 200 µm, then a 1 Hz sine".into(),
        ..Default::default()
    };
    let png = dir.path.join("run.png");
    let (data, layout) = figure(&log, &opts, &png).unwrap();
    assert_eq!(data.samples(), 16001);

    // The image has the size asked for, and every panel shows data.
    let img = Image::read(&png);
    assert_eq!((img.w, img.h), (1600, 1000));
    assert_eq!((layout.width, layout.height), (1600, 1000));
    for (name, r) in ["a", "b", "c", "d"].iter().zip(&layout.panels) {
        assert!(r.x1 - r.x0 > 300 && r.y1 - r.y0 > 150, "({name}) {r:?}");
        let ink = img.ink(r, 3);
        assert!(
            ink * 50 > area(r),
            "panel ({name}) {r:?}: {ink} data pixels of {}",
            area(r)
        );
    }
    assert!(
        img.ink(&layout.strip, 1) > 500,
        "the segment strip is empty"
    );
    assert_nothing_spills(&img, &layout);

    // The legends are outside every plotting area: their boxes miss them, and the
    // plotting areas are the same pixel for pixel without the legends.
    assert_eq!(layout.legends.len(), 5, "{:?}", layout.legends);
    for l in &layout.legends {
        for (k, p) in layout.panels.iter().enumerate() {
            assert!(!l.intersects(p), "legend {l:?} over panel {k} {p:?}");
        }
        assert!(img.ink(l, 0) > 50, "legend {l:?} is empty");
    }
    let bare = dir.path.join("run-no-legends.png");
    let (_, bare_layout) = figure(
        &log,
        &PlotOptions {
            legends: false,
            ..opts.clone()
        },
        &bare,
    )
    .unwrap();
    assert_eq!(bare_layout.panels, layout.panels);
    assert!(bare_layout.legends.is_empty());
    let bare = Image::read(&bare);
    for (k, p) in layout.panels.iter().enumerate() {
        assert_eq!(
            img.differing(&bare, p),
            0,
            "panel {k}: legend pixels inside"
        );
    }
    for l in &layout.legends {
        assert!(img.differing(&bare, l) > 50, "legend {l:?} not drawn");
    }

    // The error panel's range is set by the settled error, not by the 200 µm
    // start-up transient, which stays visible as marks at the edge.
    let (lo, hi) = layout.error_range.unwrap();
    assert!(lo < -10.0 && hi > 10.0, "{lo} .. {hi}");
    assert!(hi - lo < 120.0, "error range {lo} .. {hi} µm");
    let (t, peak) = layout
        .clipped
        .iter()
        .copied()
        .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
        .expect("the transient is marked");
    assert!(
        t < 0.2 && peak > 150.0,
        "transient mark at {t} s, {peak} µm"
    );

    // The loop panel's axes fit the data (0–3.3 A, 0–350 µm), not the configured
    // 0–5 A and 0–450 µm.
    let ((i0, i1), (x0, x1)) = layout.loop_range;
    assert!(i0 > -0.5 && i1 < 4.0, "current axis {i0} .. {i1}");
    assert!(x0 > -30.0 && x1 < 400.0, "position axis {x0} .. {x1}");
    assert!(data.loop_points() > 1000, "{}", data.loop_points());

    // Segments as replay numbers them: same count and starts as its table.
    let OpenedLog {
        config: cfg,
        events,
        samples,
        ..
    } = open_log(&log).unwrap();
    let mut summary = Summarizer::new(&events, &cfg, 1.0).unwrap();
    for s in samples {
        summary.push(&s.unwrap()).unwrap();
    }
    let report = summary.finish();
    // The shaded stretches: the two segments, and the log's last sample, taken
    // after the stop (mode off), which ends segment 2 in the table and belongs to
    // none.
    let shaded = data.segments();
    let labels: Vec<&str> = shaded.iter().map(|s| s.label.as_str()).collect();
    assert_eq!(
        labels,
        [
            "1 2dof: step 200 µm",
            "2 2dof: sine 200 ± 150 µm, 1 Hz",
            "off"
        ]
    );
    assert_eq!(report.segments.len(), 2);
    for (k, m) in report.segments.iter().enumerate() {
        let parts: Vec<_> = shaded.iter().filter(|s| s.segment == Some(k + 1)).collect();
        assert!(
            (parts[0].start_s - m.start_s).abs() < 1e-9,
            "{parts:?} vs {m:?}"
        );
        let end = parts.last().unwrap().end_s;
        assert!(
            (end - m.start_s - m.duration_s).abs() < 1e-9,
            "{parts:?} vs {m:?}"
        );
        assert_eq!(parts[0].mode, m.mode);
    }

    // SVG from the same data: µm with its real glyph, the labels, clean ticks.
    let svg = dir.path.join("run.svg");
    let layout_svg = plot::render(&data, &svg, &opts).unwrap();
    assert_eq!(layout_svg.panels, layout.panels);
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.starts_with("<svg") && text.trim_end().ends_with("</svg>"));
    assert!(text.contains(r#"width="1600""#) && text.contains(r#"height="1000""#));
    let texts = svg_texts(&text);
    for want in [
        "(a) position",
        "(b) tracking error",
        "(c) current",
        "(d) current–position loop",
        "position (µm)",
        "error (µm)",
        "filtered position x_f (µm)",
        "1 2dof: step 200 µm",
        "2 2dof: sine 200 ± 150 µm, 1 Hz",
        "feedforward u_ff",
    ] {
        assert!(texts.iter().any(|t| t == want), "`{want}` not in {texts:?}");
    }
    assert!(!text.contains("(um)"), "um instead of µm");
    // Tick labels: each axis' run of ascending numbers has one precision, whole
    // steps have none ("350", never "350.0"), negatives a true minus sign.
    let value = |t: &str| t.replace('−', "-").parse::<f64>().ok();
    let mut axes: Vec<Vec<&String>> = Vec::new();
    for t in texts.iter().filter(|t| value(t).is_some()) {
        match axes.last_mut() {
            Some(axis) if value(axis.last().unwrap()) < value(t) => axis.push(t),
            _ => axes.push(vec![t]),
        }
    }
    assert!(axes.len() >= 8, "{axes:?}");
    for axis in &axes {
        let decimals = |t: &str| t.find('.').map_or(0, |p| t.len() - p - 1);
        let d = decimals(axis[0]);
        assert!(axis.iter().all(|t| decimals(t) == d), "{axis:?}");
        if d > 0 {
            assert!(
                axis.iter().any(|t| !t.ends_with('0')),
                "decimals without need: {axis:?}"
            );
        }
        assert!(axis.iter().all(|t| !t.contains('-')), "{axis:?}");
    }
    assert!(
        texts.iter().any(|t| t.starts_with('−')),
        "a true minus sign: {axes:?}"
    );
}

#[test]
fn a_window_chooses_the_time_axis() {
    let dir = out_dir("window");
    let log = step_and_sine(&dir.path);
    let (_, whole) = figure(&log, &PlotOptions::default(), &dir.path.join("all.png")).unwrap();
    assert!(whole.time_range.0.abs() < 1e-9 && (whole.time_range.1 - 8.0005).abs() < 1e-6);

    let from_to = PlotOptions {
        from: Some(2.0),
        to: Some(5.0),
        ..Default::default()
    };
    let png = dir.path.join("from-2-to-5.png");
    let (data, l) = figure(&log, &from_to, &png).unwrap();
    assert_eq!(data.samples(), 6001);
    assert!(
        (l.time_range.0 - 2.0).abs() < 1e-9 && (l.time_range.1 - 5.0005).abs() < 1e-6,
        "{:?}",
        l.time_range
    );
    let labels: Vec<String> = data.segments().into_iter().map(|s| s.label).collect();
    assert_eq!(
        labels,
        ["1 2dof: step 200 µm", "2 2dof: sine 200 ± 150 µm, 1 Hz"]
    );
    let img = Image::read(&png);
    for r in &l.panels {
        assert!(img.ink(r, 3) * 400 > area(r), "{r:?}");
    }
    assert_nothing_spills(&img, &l);

    let svg = dir.path.join("segment-2.svg");
    let one = PlotOptions {
        segment: Some(2),
        ..Default::default()
    };
    let (data, l) = figure(&log, &one, &svg).unwrap();
    assert_eq!(data.samples(), 10000);
    assert!(
        (l.time_range.0 - 3.0).abs() < 1e-9 && (l.time_range.1 - 8.0).abs() < 1e-6,
        "{:?}",
        l.time_range
    );
    // The segment as the table has it: the log's last sample, after the stop (mode
    // off), belongs to none.
    let labels: Vec<String> = data.segments().into_iter().map(|s| s.label).collect();
    assert_eq!(labels, ["2 2dof: sine 200 ± 150 µm, 1 Hz"]);
    // The sine alone: no start-up transient, so nothing is clipped.
    assert!(l.clipped.is_empty(), "{:?}", l.clipped);
    let texts = svg_texts(&std::fs::read_to_string(&svg).unwrap());
    assert!(!texts.iter().any(|t| t.contains("step")), "{texts:?}");

    // A window the log does not have is refused by name, and nothing is written.
    let e = figure(
        &log,
        &PlotOptions {
            segment: Some(3),
            ..Default::default()
        },
        &dir.path.join("segment-3.png"),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("--segment 3: the log has 2 segments"), "{e}");
    let late = dir.path.join("late.png");
    let e = figure(
        &log,
        &PlotOptions {
            from: Some(20.0),
            ..Default::default()
        },
        &late,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        e.contains("no samples in the plot window 20 s .. the end")
            && e.contains("the log spans 0 s .. 8"),
        "{e}"
    );
    assert!(!late.exists());
    assert!(!dir.path.join("segment-3.png").exists());
}

#[test]
fn the_hysteresis_loop_of_a_current_mode_triangle() {
    let dir = out_dir("loop");
    let log = simulate(
        &dir.path,
        "triangle.mcap",
        &[
            "--mode",
            "current",
            "-r",
            "triangle:offset=2.5A,amplitude=2.5A,frequency=0.5Hz,for=4s",
        ],
    );
    let png = dir.path.join("triangle.png");
    let (data, l) = figure(&log, &PlotOptions::default(), &png).unwrap();
    let ((i0, i1), _) = l.loop_range;
    assert!(
        i0 < 0.0 && i0 > -0.5 && i1 > 5.0 && i1 < 5.5,
        "{i0} .. {i1}"
    );
    assert_eq!(l.error_range, None, "no position mode, no error range");
    assert_eq!(
        data.segments()[0].label,
        "1 current: triangle 2.5 ± 2.5 A, 0.5 Hz"
    );
    let img = Image::read(&png);
    assert_nothing_spills(&img, &l);
    let [pa, pb, pc, pd] = l.panels;
    for r in [pa, pc, pd] {
        assert!(img.ink(&r, 3) * 400 > area(&r), "{r:?}");
    }
    // (b) says why it is empty, in its middle, and draws nothing else.
    let ink_b = img.ink(&pb, 3);
    assert!(ink_b > 0 && ink_b * 50 < area(&pb), "{ink_b}");
}

/// A daemon-like log: a minute in mode off, then 2dof and a step. The segment
/// window shows the step alone; the whole figure labels the stretch off.
#[test]
fn a_long_stretch_in_mode_off_and_the_segment_after_it() {
    let dir = out_dir("daemon-like");
    let cfg = Config::default();
    let rate = cfg.loop_.rate_hz;
    let off = (60.0 * rate) as u64;
    let on = (4.0 * rate) as u64;
    let step = Reference::Step { value: 150e-6 };
    let events = vec![
        LoopEvent::Started { seq: 0 },
        LoopEvent::Applied {
            seq: off,
            command: Command::Mode(Mode::TwoDof),
        },
        LoopEvent::Applied {
            seq: off,
            command: Command::Reference(step),
        },
        LoopEvent::Stopped { seq: off + on - 1 },
    ];
    let sample = |seq: u64| {
        let t = seq as f64 / rate;
        let mut s = Sample {
            seq,
            t,
            ..Default::default()
        };
        if seq >= off {
            let since = t - off as f64 / rate;
            let x = 150e-6 * (1.0 - (-since / 0.05).exp());
            s.mode = Mode::TwoDof;
            s.reference = 150e-6;
            s.position = (x + 8e-6 * (seq as f64 * 1.7).sin()) as f32;
            s.position_filtered = x as f32;
            s.error = (150e-6 - x) as f32;
            s.u_ff = 2.0;
            s.u_pi = (0.5 * (-since / 0.05).exp()) as f32;
            s.current = s.u_ff + s.u_pi;
        }
        s
    };
    let draw = |opts: &PlotOptions, out: &Path| {
        let mut data = PlotData::for_log(&cfg, &events, opts).unwrap();
        for seq in 0..off + on {
            data.push(&sample(seq));
        }
        let l = plot::render(&data, out, opts).unwrap();
        (data, l)
    };
    let (data, l) = draw(&PlotOptions::default(), &dir.path.join("all.svg"));
    let labels: Vec<String> = data.segments().into_iter().map(|s| s.label).collect();
    assert_eq!(labels, ["off", "1 2dof: step 150 µm"]);
    assert!(l.time_range.1 > 63.9);

    let png = dir.path.join("segment-1.png");
    let (data, l) = draw(
        &PlotOptions {
            segment: Some(1),
            ..Default::default()
        },
        &png,
    );
    assert_eq!(data.samples(), on);
    assert!(
        (l.time_range.0 - 60.0).abs() < 1e-9 && l.time_range.1 < 64.01,
        "{:?}",
        l.time_range
    );
    let img = Image::read(&png);
    for r in &l.panels {
        assert!(img.ink(r, 3) * 400 > area(r), "{r:?}");
    }
    assert_nothing_spills(&img, &l);
}

/// The figure through `msmctl replay --plot` as a process.
#[test]
fn msmctl_replay_draws_the_figure() {
    let dir = out_dir("cli");
    let log = step_and_sine(&dir.path);
    for name in ["cli.svg", "cli.png"] {
        let out = dir.path.join(name);
        let o = Process::new(env!("CARGO_BIN_EXE_msmctl"))
            .arg("replay")
            .arg(&log)
            .arg("--plot")
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(String::from_utf8_lossy(&o.stdout).contains(&format!("plot: {}", out.display())));
        if name.ends_with(".svg") {
            let text = std::fs::read_to_string(&out).unwrap();
            assert!(text.contains("position (µm)") && text.contains("(d) current–position loop"));
        } else {
            let img = Image::read(&out);
            assert_eq!((img.w, img.h), (1600, 1000));
        }
    }
    // The window flags: a time range, one segment, and a segment the log lacks.
    let run = |args: &[&str]| {
        Process::new(env!("CARGO_BIN_EXE_msmctl"))
            .arg("replay")
            .arg(&log)
            .args(args)
            .output()
            .unwrap()
    };
    let window = dir.path.join("window.svg");
    let o = run(&[
        "--plot",
        window.to_str().unwrap(),
        "--from",
        "2s",
        "--to",
        "5s",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(std::fs::read_to_string(&window)
        .unwrap()
        .contains("time t (s)"));
    let seg = dir.path.join("segment.png");
    let o = run(&["--plot", seg.to_str().unwrap(), "--segment", "2"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let bad = dir.path.join("bad.png");
    let o = run(&["--plot", bad.to_str().unwrap(), "--segment", "7"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--segment 7"));
    assert!(!bad.exists(), "no figure for a refused window");
    let o = run(&["--from", "2s"]);
    assert!(!o.status.success(), "--from needs --plot");
}

/// A loop line that drifts slowly is drawn unbroken: every pixel column it
/// crosses has its colour (plotters' own 1-pixel lines drop pixels of short
/// segments, which drew a slow drift as dots).
#[test]
fn a_slow_drift_in_the_loop_is_an_unbroken_line() {
    let dir = out_dir("drift");
    let cfg = Config::default();
    let events = vec![
        LoopEvent::Applied {
            seq: 0,
            command: Command::Mode(Mode::Current),
        },
        LoopEvent::Applied {
            seq: 0,
            command: Command::Reference(Reference::Step { value: 1.0 }),
        },
    ];
    // Up 300 µm at 2 A, then 2 A → 1 A while the position wanders by a micrometre
    // (the filtered noise of a hold, as a daemon's PI winds down).
    let n = 20_000u64;
    let sample = |seq: u64| {
        let (i, x) = if seq < n / 4 {
            (2.0, 300e-6 * seq as f64 / (n / 4) as f64)
        } else {
            let f = (seq - n / 4) as f64 / (n - n / 4) as f64;
            (2.0 - f, 300e-6 + 1e-6 * (seq as f64 * 0.013).sin())
        };
        Sample {
            seq,
            t: seq as f64 / cfg.loop_.rate_hz,
            mode: Mode::Current,
            reference: i as f32,
            current: i as f32,
            position: x as f32,
            position_filtered: x as f32,
            ..Default::default()
        }
    };
    let opts = PlotOptions::default();
    let mut data = PlotData::for_log(&cfg, &events, &opts).unwrap();
    for seq in 0..n {
        data.push(&sample(seq));
    }
    let png = dir.path.join("drift.png");
    let l = plot::render(&data, &png, &opts).unwrap();
    let img = Image::read(&png);
    let p = l.panels[3];
    let ((i0, i1), (x0, x1)) = l.loop_range;
    let col = |i: f64| p.x0 + ((i - i0) / (i1 - i0) * (p.x1 - p.x0) as f64) as i32;
    let row = |x: f64| p.y1 - ((x - x0) / (x1 - x0) * (p.y1 - p.y0) as f64) as i32;
    let line = [31, 90, 180];
    let (top, bottom) = (row(310.0), row(295.0));
    let mut missing = Vec::new();
    for x in col(1.05)..col(1.95) {
        if !(top..bottom).any(|y| img.px(x, y) == line) {
            missing.push(x);
        }
    }
    assert!(col(1.95) - col(1.05) > 300);
    assert!(missing.is_empty(), "columns without the line: {missing:?}");
    assert_nothing_spills(&img, &l);
}
