//! `msmctl watch` under a real terminal (tmux): the plot is drawn beside the numbers
//! and follows a step; without a terminal it prints plain lines.

mod common;

use common::daemon::{msmctl, Daemon};
use std::process::Command;
use std::time::{Duration, Instant};

fn tmux(args: &[&str]) -> String {
    let out = Command::new("tmux").args(args).output().unwrap();
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The top label of the first plot's y axis (µm).
fn top_label(pane: &str) -> Option<f64> {
    let lines: Vec<&str> = pane.lines().collect();
    let title = lines
        .iter()
        .position(|l| l.contains("reference and position"))?;
    let parts: Vec<&str> = lines.get(title + 1)?.split('│').collect();
    parts.get(3)?.trim().parse().ok()
}

fn wait_pane(session: &str, what: &str, ok: impl Fn(&str) -> bool) -> String {
    let t = Instant::now();
    loop {
        let pane = tmux(&["capture-pane", "-p", "-t", session]);
        if ok(&pane) {
            return pane;
        }
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "{what}; the pane shows:\n{pane}"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

struct Session(String);

impl Drop for Session {
    fn drop(&mut self) {
        let _ = Command::new("tmux")
            .args(["kill-session", "-t", &self.0])
            .output();
    }
}

#[test]
fn watch_draws_the_plot_in_a_terminal_and_follows_a_step() {
    if Command::new("tmux").arg("-V").output().is_err() {
        assert!(
            std::env::var("CI").is_err(),
            "tmux is missing; .ci/run installs it"
        );
        eprintln!("skipped: tmux is not installed");
        return;
    }
    let d = Daemon::start("[control]\nmode = \"2dof\"\nreference = \"step:value=200um\"\n");
    let session = Session(format!("msmd-watch-{}", std::process::id()));
    let cmd = format!(
        "{} watch --socket {} --window 4s; sleep 60",
        env!("CARGO_BIN_EXE_msmctl"),
        d.socket.display()
    );
    tmux(&[
        "new-session",
        "-d",
        "-s",
        &session.0,
        "-x",
        "160",
        "-y",
        "40",
        &cmd,
    ]);
    let braille = |p: &str| {
        p.chars()
            .filter(|c| ('\u{2801}'..='\u{28ff}').contains(c))
            .count()
    };
    let pane = wait_pane(&session.0, "a plot of 200 um beside the numbers", |p| {
        p.contains("reference   200.0 um")
            && p.contains("error, µm")
            && braille(p) > 40
            && top_label(p).is_some_and(|y| (200.0..260.0).contains(&y))
    });
    assert!(
        pane.contains("error filt.") && pane.contains("error meas."),
        "{pane}"
    );
    assert_eq!(d.req(r#"{"cmd":"step","value":3e-4}"#)["ok"], true);
    wait_pane(&session.0, "the plot follows the step to 300 um", |p| {
        p.contains("reference   300.0 um") && top_label(p).is_some_and(|y| y >= 300.0)
    });
    // q quits and gives the terminal back.
    tmux(&["send-keys", "-t", &session.0, "q"]);
    wait_pane(&session.0, "watch quits on q", |p| !p.contains("error, µm"));
}

#[test]
fn watch_prints_plain_lines_without_a_terminal() {
    let d = Daemon::start("[control]\nmode = \"2dof\"\nreference = \"step:value=200um\"\n");
    let out = msmctl(&[
        "watch",
        "--socket",
        d.socket.to_str().unwrap(),
        "--count",
        "5",
    ]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    let samples: Vec<&str> = text.lines().filter(|l| l.starts_with("t ")).collect();
    assert_eq!(samples.len(), 5, "{text}");
    assert!(
        samples[0].contains("err(filt)") && samples[0].contains("err(meas)"),
        "{text}"
    );
    assert!(
        !text.contains('\u{1b}'),
        "no terminal codes in a pipe: {text}"
    );
}
