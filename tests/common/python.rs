//! The independent MCAP reader: `python3 scripts/check_mcap.py FILE` (the Python
//! `mcap` package with `mcap-ros1-support`). With `CI` set a missing reader fails the
//! test; elsewhere the check is skipped with a notice, so a fresh clone with only the
//! Rust toolchain passes `cargo test` (`.ci/run` installs the packages).

use std::path::Path;
use std::process::Command;

/// The reader's JSON summary of `file`, or `None` when the reader is not installed
/// and this is not CI.
pub fn check(file: &Path) -> Option<serde_json::Value> {
    let available = Command::new("python3")
        .args(["-c", "import mcap, mcap_ros1"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !available {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI: the Python reader is missing (pip install mcap mcap-ros1-support)"
        );
        eprintln!("skipped: the independent Python MCAP reader is not installed (pip install mcap mcap-ros1-support)");
        return None;
    }
    let out = Command::new("python3")
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/scripts/check_mcap.py"
        ))
        .arg(file)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "check_mcap.py failed on {}:\n{}",
        file.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    Some(serde_json::from_slice(&out.stdout).expect("check_mcap.py prints JSON"))
}
