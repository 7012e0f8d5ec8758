//! `msmctl demo`: the seed paper's experiment on the mock rig — a step and a 1 Hz
//! sine, modes pi, ff and 2dof, `filter_reference` off (the seed) and on.

use crate::config::Config;
use crate::demo::{self, CaseResult};
use crate::sim::McapSink;
use std::path::PathBuf;

/// Arguments of `msmctl demo`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Config file (default /etc/msmd/msmd.toml if it exists, else the built-in defaults).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Directory for the MCAP logs (created; existing logs are not overwritten).
    #[arg(long, default_value = "msmd-demo")]
    pub out_dir: PathBuf,
    /// Seed of the mock rig's noise (overrides daq.mock.seed).
    #[arg(long)]
    pub seed: Option<u64>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let (mut cfg, _) = Config::resolve(args.config.as_deref())?;
    if let Some(seed) = args.seed {
        cfg.daq.mock.seed = seed;
    }
    std::fs::create_dir_all(&args.out_dir)
        .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", args.out_dir.display()))?;
    println!(
        "The seed's experiment on the mock rig ({} operators, gain error {:+.0} %, noise {:.0} um, seed {}):",
        cfg.model.alpha.len() * cfg.daq.mock.operators_per_branch,
        cfg.daq.mock.gain_error * 100.0,
        cfg.daq.mock.noise_m * 1e6,
        cfg.daq.mock.seed
    );
    println!(
        "  {} then {}; metrics after {} s in each.\n",
        demo::STEP,
        demo::SINE,
        demo::SETTLE_S
    );
    let mut results: Vec<CaseResult> = Vec::new();
    let mut files = Vec::new();
    for case in demo::cases() {
        let path = unique(&args.out_dir, &format!("demo-{}", case.name()));
        let mut c = cfg.clone();
        c.control.filter_reference = case.filter_reference;
        let mut sink = McapSink::create(&path, &c)?;
        let r = demo::run_case(&cfg, &case, &mut sink)?;
        sink.finish()?;
        results.push(r);
        files.push(path);
    }
    print!("{}", demo::table(&results));
    println!(
        "\nseed = filter_reference off (e = x* − F·x, the paper); filtered = e = F·x* − F·x.\n\
         steady: mean error over the last 0.5 s of the step (ff alone keeps the model-error bias);\n\
         steady, rms, max: reference − measured position (includes the sensor noise);\n\
         settle, over: the filtered position (band 2 % of the step, at least 5 um; never: not inside it for the step's last 0.5 s)."
    );
    println!("\nlogs (open in Foxglove, or `msmctl replay FILE...`):");
    for f in &files {
        println!("  {}", f.display());
    }
    Ok(())
}

/// `dir/stem.mcap`, or `stem-1.mcap`, ... if taken.
fn unique(dir: &std::path::Path, stem: &str) -> PathBuf {
    let mut p = dir.join(format!("{stem}.mcap"));
    let mut i = 1;
    while p.exists() {
        p = dir.join(format!("{stem}-{i}.mcap"));
        i += 1;
    }
    p
}
