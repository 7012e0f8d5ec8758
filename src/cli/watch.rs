//! `msmctl watch`: the live view. On a terminal, the last seconds of reference and
//! position and of the two errors as plots beside the numbers (ratatui); elsewhere
//! (a pipe, a file) one plain line per sample and a loop line every second.

use super::daemon::Connection;
use super::status_text::{format_stats, learn_text, loop_text};
use super::units;
use crate::ipc::client::Client;
use crate::ipc::Status;
use crate::sample::Sample;
use anyhow::bail;
use std::collections::VecDeque;
use std::time::{Duration, Instant};

enum Event {
    Sample(Sample),
    Failed(String),
    Ended,
}

/// Run the live view: `rate` samples per second, the last `window_s` seconds plotted,
/// until quit or `count` samples.
pub fn watch(
    conn: &Connection,
    rate: f64,
    window_s: f64,
    count: Option<u64>,
) -> anyhow::Result<()> {
    use std::io::IsTerminal;
    let mut status_client = conn.connect()?;
    let first = status_client.status()?;
    let sub = conn.connect()?.subscribe(rate)?;
    let (tx, rx) = std::sync::mpsc::sync_channel::<Event>(4096);
    std::thread::spawn(move || {
        for item in sub {
            let ev = match item {
                Ok(s) => Event::Sample(s),
                Err(e) => Event::Failed(e.to_string()),
            };
            let stop = matches!(ev, Event::Failed(_));
            if tx.send(ev).is_err() || stop {
                return;
            }
        }
        let _ = tx.send(Event::Ended);
    });
    if std::io::stdout().is_terminal() {
        terminal::run(&mut status_client, first, &rx, window_s, count)
    } else {
        lines(&mut status_client, first, &rx, count)
    }
}

fn lines(
    status: &mut Client,
    first: Status,
    rx: &std::sync::mpsc::Receiver<Event>,
    count: Option<u64>,
) -> anyhow::Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let mut seen = 0u64;
    let mut last_status = Instant::now();
    writeln!(out, "{}", loop_text(&first))?;
    if let Some(l) = learn_text(&first) {
        writeln!(out, "{l}")?;
    }
    loop {
        match rx.recv_timeout(Duration::from_secs(1)) {
            Ok(Event::Sample(s)) => {
                if writeln!(out, "{}", sample_text(&s)).is_err() {
                    // The reader went away (a closed pipe): done.
                    return Ok(());
                }
                seen += 1;
                if count.is_some_and(|n| seen >= n) {
                    return Ok(());
                }
            }
            Ok(Event::Failed(e)) => bail!("subscription failed: {e}"),
            Ok(Event::Ended) => bail!("msmd closed the subscription"),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                bail!("msmd closed the subscription")
            }
        }
        if last_status.elapsed() >= Duration::from_secs(1) {
            last_status = Instant::now();
            let s = status.status()?;
            if writeln!(out, "{}", loop_text(&s)).is_err() {
                return Ok(());
            }
            if let Some(l) = learn_text(&s) {
                if writeln!(out, "{l}").is_err() {
                    return Ok(());
                }
            }
        }
    }
}

/// One sample as a plain line: the reference, the measured position, both errors
/// (`err` the filtered one the PI acts on, `meas` reference − measured position).
pub fn sample_text(s: &Sample) -> String {
    let current_mode = !s.mode.is_position();
    let mode = s.mode.as_str();
    let value = |v: f32| {
        if current_mode {
            units::fmt_current(v as f64)
        } else {
            units::fmt_position(v as f64)
        }
    };
    format!(
        "t {:>10.3} s  {:<7} ref {:>12}  pos {:>10}  err(filt) {:>10}  err(meas) {:>10}  cur {:>9}{}",
        s.t,
        mode,
        value(s.reference),
        units::fmt_position(s.position as f64),
        filtered_error(s),
        measured_error(s),
        units::fmt_current(s.current as f64),
        flag_text(s.flags)
    )
}

/// The error the PI acts on (filtered), in lab units; only position modes have one.
fn filtered_error(s: &Sample) -> String {
    match s.mode {
        m if m.is_position() => units::fmt_position(s.error as f64),
        _ => "-".into(),
    }
}

/// Reference − measured position (sensor noise included); position modes only.
fn measured_error(s: &Sample) -> String {
    match s.mode {
        m if m.is_position() => units::fmt_position((s.reference - s.position) as f64),
        _ => "-".into(),
    }
}

fn flag_text(flags: u8) -> String {
    use crate::control::flags::*;
    let mut out = String::new();
    for (bit, name) in [
        (SATURATED, " SAT"),
        (OVERRUN, " OVR"),
        (DAQ_FAULT, " DAQ"),
        (SAFE_STATE, " SAFE"),
    ] {
        if flags & bit != 0 {
            out.push_str(name);
        }
    }
    out
}

/// The last `window_s` seconds of samples, by controller time.
struct History {
    window_s: f64,
    samples: VecDeque<Sample>,
}

impl History {
    fn push(&mut self, s: Sample) {
        if self.samples.back().is_some_and(|b| s.t < b.t) {
            // The daemon restarted: start afresh.
            self.samples.clear();
        }
        self.samples.push_back(s);
        while self
            .samples
            .front()
            .is_some_and(|f| s.t - f.t > self.window_s)
        {
            self.samples.pop_front();
        }
    }

    /// The series `f` as (t, value) points, `scale` applied.
    fn series(&self, f: impl Fn(&Sample) -> Option<f64>) -> Vec<(f64, f64)> {
        self.samples
            .iter()
            .filter_map(|s| f(s).map(|v| (s.t, v)))
            .collect()
    }
}

/// Bounds of a set of series with a small margin; never empty.
fn bounds<'a>(series: impl IntoIterator<Item = &'a [(f64, f64)]>) -> [f64; 2] {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for s in series {
        for &(_, v) in s {
            if v.is_finite() {
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
    }
    if !lo.is_finite() {
        return [-1.0, 1.0];
    }
    let span = (hi - lo).max(1e-9);
    let pad = span * 0.08 + if hi == lo { 1.0 } else { 0.0 };
    [lo - pad, hi + pad]
}

mod terminal {
    use super::*;
    use crossterm::event::{self, Event as TermEvent, KeyCode, KeyEventKind, KeyModifiers};
    use ratatui::layout::{Constraint, Direction, Layout, Rect};
    use ratatui::style::{Color, Style};
    use ratatui::symbols::Marker;
    use ratatui::text::{Line, Span};
    use ratatui::widgets::{Axis, Block, Borders, Chart, Dataset, GraphType, Paragraph, Wrap};
    use ratatui::Frame;

    pub(super) fn run(
        status: &mut Client,
        first: Status,
        rx: &std::sync::mpsc::Receiver<Event>,
        window_s: f64,
        count: Option<u64>,
    ) -> anyhow::Result<()> {
        let mut term = ratatui::try_init()?;
        let result = (|| -> anyhow::Result<()> {
            let mut stat = first;
            let mut last_status = Instant::now();
            let mut history = History {
                window_s,
                samples: VecDeque::new(),
            };
            let mut seen = 0u64;
            let mut worst_error: f64 = 0.0;
            loop {
                loop {
                    match rx.try_recv() {
                        Ok(Event::Sample(s)) => {
                            if s.mode.is_position() {
                                worst_error = worst_error.max((s.error as f64).abs());
                            }
                            history.push(s);
                            seen += 1;
                        }
                        Ok(Event::Failed(e)) => bail!("subscription failed: {e}"),
                        Ok(Event::Ended) | Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                            bail!("msmd closed the subscription")
                        }
                        Err(std::sync::mpsc::TryRecvError::Empty) => break,
                    }
                }
                if last_status.elapsed() >= Duration::from_secs(1) {
                    last_status = Instant::now();
                    stat = status.status()?;
                }
                term.draw(|f| draw(f, &history, &stat, worst_error))?;
                if count.is_some_and(|n| seen >= n) {
                    return Ok(());
                }
                if event::poll(Duration::from_millis(100))? {
                    if let TermEvent::Key(k) = event::read()? {
                        let quit = k.kind != KeyEventKind::Release
                            && (matches!(k.code, KeyCode::Char('q') | KeyCode::Esc)
                                || (k.code == KeyCode::Char('c')
                                    && k.modifiers.contains(KeyModifiers::CONTROL)));
                        if quit {
                            return Ok(());
                        }
                    }
                }
            }
        })();
        ratatui::restore();
        result
    }

    fn draw(f: &mut Frame, h: &History, stat: &Status, worst_error: f64) {
        let area = f.area();
        // Beside the numbers on a wide terminal, below them on a narrow one.
        let wide = area.width >= 110;
        let split = Layout::default()
            .direction(if wide {
                Direction::Horizontal
            } else {
                Direction::Vertical
            })
            .constraints(if wide {
                [Constraint::Length(62), Constraint::Min(40)]
            } else {
                [Constraint::Length(20), Constraint::Min(10)]
            })
            .split(area);
        numbers(f, split[0], h, stat, worst_error);
        let plots = Layout::default()
            .direction(Direction::Vertical)
            .constraints([Constraint::Percentage(60), Constraint::Percentage(40)])
            .split(split[1]);
        let current_mode = h.samples.back().is_some_and(|s| !s.mode.is_position());
        let (unit, scale) = if current_mode {
            ("A", 1.0)
        } else {
            ("µm", 1e6)
        };
        let reference = h.series(|s| Some(s.reference as f64 * scale));
        let position = h.series(|s| {
            Some(if current_mode {
                s.current as f64
            } else {
                s.position_filtered as f64 * 1e6
            })
        });
        let measured = h.series(|s| (!current_mode).then_some(s.position as f64 * 1e6));
        let mut sets = vec![
            dataset("reference", &reference, Color::Yellow),
            dataset(
                if current_mode {
                    "current"
                } else {
                    "position (filtered)"
                },
                &position,
                Color::Cyan,
            ),
        ];
        if !current_mode {
            sets.insert(
                1,
                dataset("position (measured)", &measured, Color::DarkGray),
            );
        }
        let y = bounds([&reference[..], &position[..], &measured[..]]);
        chart(
            f,
            plots[0],
            sets,
            h,
            &format!("reference and position, {unit}"),
            unit,
            y,
        );
        let err_f = h.series(|s| s.mode.is_position().then_some(s.error as f64 * 1e6));
        let err_m = h.series(|s| {
            s.mode
                .is_position()
                .then_some((s.reference - s.position) as f64 * 1e6)
        });
        let y = bounds([&err_f[..]]);
        let sets = vec![
            dataset("measured x*−x (noisy)", &err_m, Color::DarkGray),
            dataset("filtered (the PI's)", &err_f, Color::Red),
        ];
        chart(f, plots[1], sets, h, "error, µm", "µm", y);
    }

    /// A line and its legend entry (name, colour).
    type Series<'a> = (Dataset<'a>, (&'a str, Color));

    fn dataset<'a>(name: &'a str, data: &'a [(f64, f64)], color: Color) -> Series<'a> {
        let d = Dataset::default()
            .marker(Marker::Braille)
            .graph_type(GraphType::Line)
            .style(Style::default().fg(color))
            .data(data);
        (d, (name, color))
    }

    fn label(v: f64) -> Span<'static> {
        let a = v.abs();
        Span::raw(if a >= 100.0 || a == 0.0 {
            format!("{v:.0}")
        } else if a >= 1.0 {
            format!("{v:.1}")
        } else {
            format!("{v:.3}")
        })
    }

    fn chart(
        f: &mut Frame,
        area: Rect,
        sets: Vec<Series>,
        h: &History,
        title: &str,
        unit: &str,
        y: [f64; 2],
    ) {
        // The window ends at the newest sample (or at its own length, at the start).
        let t1 = h.samples.back().map_or(0.0, |b| b.t).max(h.window_s);
        let t0 = t1 - h.window_s;
        // The legend is the title, coloured like the lines: nothing covers the data.
        let mut spans = vec![Span::raw(format!("{title}: "))];
        for (i, (name, color)) in sets.iter().map(|d| d.1).enumerate() {
            if i > 0 {
                spans.push(Span::raw(", "));
            }
            spans.push(Span::styled(name, Style::default().fg(color)));
        }
        let sets: Vec<Dataset> = sets.into_iter().map(|d| d.0).collect();
        let chart = Chart::new(sets)
            .legend_position(None)
            .block(
                Block::default()
                    .borders(Borders::ALL)
                    .title(Line::from(spans)),
            )
            .x_axis(
                Axis::default()
                    .title("t, s")
                    .bounds([t0, t1])
                    .labels([label(t0), label(t1)]),
            )
            .y_axis(Axis::default().title(unit.to_string()).bounds(y).labels([
                label(y[0]),
                label((y[0] + y[1]) / 2.0),
                label(y[1]),
            ]));
        f.render_widget(chart, area);
    }

    fn numbers(f: &mut Frame, area: Rect, h: &History, stat: &Status, worst_error: f64) {
        let mut lines: Vec<Line> = Vec::new();
        lines.push(Line::from("msmctl watch — q or Ctrl-C quits"));
        match h.samples.back() {
            Some(s) => {
                let current_mode = !s.mode.is_position();
                let mode = s.mode.as_str();
                let v = |x: f64| {
                    if current_mode {
                        units::fmt_current(x)
                    } else {
                        units::fmt_position(x)
                    }
                };
                lines.push(Line::from(format!(
                    "mode        {mode}{}",
                    flag_text(s.flags)
                )));
                lines.push(Line::from(format!("reference   {}", v(s.reference as f64))));
                lines.push(Line::from(format!(
                    "  running   {}",
                    crate::control::reference::lab_units(&stat.reference, current_mode)
                )));
                lines.push(Line::from(format!(
                    "position    {}",
                    units::fmt_position(s.position as f64)
                )));
                lines.push(Line::from(format!(
                    "  filtered  {}",
                    units::fmt_position(s.position_filtered as f64)
                )));
                lines.push(Line::from(format!(
                    "error filt. {}   (the PI's; largest {})",
                    filtered_error(s),
                    units::fmt_position(worst_error)
                )));
                lines.push(Line::from(format!(
                    "error meas. {}   (x* − x, sensor noise in)",
                    measured_error(s)
                )));
                lines.push(Line::from(format!(
                    "current     {}   (ff {}, pi {})",
                    units::fmt_current(s.current as f64),
                    units::fmt_current(s.u_ff as f64),
                    units::fmt_current(s.u_pi as f64)
                )));
                lines.push(Line::from(format!(
                    "time        {:.3} s (seq {})",
                    s.t, s.seq
                )));
            }
            None => lines.push(Line::from("waiting for samples…")),
        }
        lines.push(Line::from(""));
        for l in format_stats(stat).lines() {
            lines.push(Line::from(l.to_string()));
        }
        let p = Paragraph::new(lines)
            .block(Block::default().borders(Borders::ALL).title("now"))
            .wrap(Wrap { trim: false });
        f.render_widget(p, area);
    }
}
