//! `replay --plot`: PNG and SVG figures of simulated runs. Set `REPLAY_PLOT_DIR` to
//! keep the figures for a look.

use msmd::analysis::plot::{self, PlotData, PlotOptions};
use msmd::cli::units::parse_reference;
use msmd::config::Config;
use msmd::control::Mode;
use msmd::sample::{LoopEvent, Sample};
use msmd::sim::{self, Plan, Sink};
use std::path::PathBuf;

struct ToPlot(PlotData);

impl Sink for ToPlot {
    fn sample(&mut self, s: &Sample) -> anyhow::Result<()> {
        self.0.push(s);
        Ok(())
    }
    fn event(&mut self, _: &LoopEvent, _: u64) -> anyhow::Result<()> {
        Ok(())
    }
}

fn out_dir() -> (Option<tempfile::TempDir>, PathBuf) {
    match std::env::var_os("REPLAY_PLOT_DIR") {
        Some(d) => (None, PathBuf::from(d)),
        None => {
            let t = tempfile::tempdir().unwrap();
            let p = t.path().to_path_buf();
            (Some(t), p)
        }
    }
}

fn run(mode: Mode, refs: &[&str]) -> PlotData {
    let cfg = Config::default();
    let plan = Plan {
        mode,
        segments: refs.iter().map(|r| parse_reference(r).unwrap()).collect(),
    };
    let mut sink = ToPlot(PlotData::new(&cfg, 1200).unwrap());
    sim::run(&cfg, &plan, 0.0, &mut sink).unwrap();
    sink.0
}

#[test]
fn png_and_svg_of_a_closed_loop_run() {
    let data = run(
        Mode::TwoDof,
        &[
            "step:value=200um,for=2s",
            "sine:offset=200um,amplitude=150um,frequency=1Hz,for=4s",
        ],
    );
    let (_keep, dir) = out_dir();
    let opts = PlotOptions {
        title: "2dof: step 200 um, 1 Hz sine".into(),
        ..Default::default()
    };
    let png = dir.join("replay-2dof.png");
    let svg = dir.join("replay-2dof.svg");
    plot::render(&data, &png, &opts).unwrap();
    plot::render(&data, &svg, &opts).unwrap();
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    assert!(
        bytes.len() > 20_000,
        "a figure with four panels: {} bytes",
        bytes.len()
    );
    let text = std::fs::read_to_string(&svg).unwrap();
    for caption in [
        "(a) reference and position",
        "(b) error",
        "(c) current",
        "(d) current-position loop",
    ] {
        assert!(text.contains(caption), "{caption} missing from the SVG");
    }
    assert!(text.contains("u_ff") && text.contains("position filtered"));
}

#[test]
fn the_hysteresis_loop_of_a_current_mode_triangle() {
    let data = run(
        Mode::Current,
        &["triangle:offset=2.5A,amplitude=2.5A,frequency=0.5Hz,for=4s"],
    );
    assert_eq!(data.outside_loop(), 0);
    let (_keep, dir) = out_dir();
    let png = dir.join("replay-loop.png");
    plot::render(
        &data,
        &png,
        &PlotOptions {
            title: "current mode, 0.5 Hz triangle 0-5 A".into(),
            ..Default::default()
        },
    )
    .unwrap();
    assert!(std::fs::metadata(&png).unwrap().len() > 20_000);
}
