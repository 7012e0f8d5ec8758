//! The README's examples, run as written and in order against a daemon on the mock
//! rig, so the README cannot drift from the CLI.
//!
//! Every ```sh block runs in one bash session (`set -e`), with the debug binaries as
//! `msmd` and `msmctl` on PATH; `cargo run --release --bin X --` becomes `X`, and
//! `/tmp/` a private directory. A ```python block runs with python3 where the `mcap`
//! reader and pyarrow are installed (always in CI). Blocks marked ```sh no-run (installation,
//! `cargo test` itself) are skipped.

use std::path::Path;
use std::process::Command;

#[derive(Debug)]
enum Block {
    Sh(String),
    Python(String),
}

fn blocks(readme: &str) -> Vec<Block> {
    let mut out = Vec::new();
    let mut lines = readme.lines();
    while let Some(l) = lines.next() {
        let Some(info) = l.trim_start().strip_prefix("```") else {
            continue;
        };
        let info = info.trim().to_string();
        let mut body = String::new();
        for b in lines.by_ref() {
            if b.trim_start().starts_with("```") {
                break;
            }
            body.push_str(b);
            body.push('\n');
        }
        match info.as_str() {
            "sh" => out.push(Block::Sh(body)),
            "python" => out.push(Block::Python(body)),
            _ => {}
        }
    }
    out
}

/// The README's text with the substitutions that let it run here.
fn localise(text: &str, tmp: &Path) -> String {
    let mut s = text
        .replace("cargo run --release --bin msmctl --", "msmctl")
        .replace("cargo run --release --bin msmd --", "msmd")
        .replace("/tmp/", &format!("{}/", tmp.display()));
    s.push('\n');
    s
}

fn python_has_mcap() -> bool {
    Command::new("python3")
        .args(["-c", "import mcap, mcap_ros1, pyarrow.parquet"])
        .output()
        .is_ok_and(|o| o.status.success())
}

#[test]
fn the_readme_examples_run_as_written() {
    let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md"))
        .expect("README.md");
    let blocks = blocks(&readme);
    assert!(
        blocks.iter().filter(|b| matches!(b, Block::Sh(_))).count() >= 3,
        "the README has runnable examples"
    );
    let tmp = tempfile::tempdir().unwrap();
    let bin = tmp.path().join("bin");
    std::fs::create_dir(&bin).unwrap();
    for (name, exe) in [
        ("msmd", env!("CARGO_BIN_EXE_msmd")),
        ("msmctl", env!("CARGO_BIN_EXE_msmctl")),
    ] {
        std::os::unix::fs::symlink(exe, bin.join(name)).unwrap();
    }
    let work = tmp.path().join("work");
    std::fs::create_dir(&work).unwrap();
    let mut script = String::from(
        "set -euo pipefail\n\
         trap 'jobs -p | xargs -r kill 2>/dev/null; wait 2>/dev/null || true' EXIT\n",
    );
    let python = python_has_mcap();
    if !python {
        assert!(
            std::env::var("CI").is_err(),
            "python3 with mcap, mcap-ros1-support and pyarrow is missing; .ci/run installs them"
        );
        eprintln!("the README's Python examples are skipped: mcap or pyarrow is not installed");
    }
    for (i, b) in blocks.iter().enumerate() {
        match b {
            Block::Sh(text) => {
                script.push_str(&format!("echo '--- README block {i}'\n"));
                script.push_str(&localise(text, tmp.path()));
            }
            Block::Python(text) if python => {
                let file = tmp.path().join(format!("readme-{i}.py"));
                std::fs::write(&file, localise(text, tmp.path())).unwrap();
                script.push_str(&format!(
                    "echo '--- README block {i} (python)'\npython3 {}\n",
                    file.display()
                ));
            }
            Block::Python(_) => {}
        }
    }
    let out = Command::new("bash")
        .arg("-c")
        .arg(&script)
        .current_dir(&work)
        .env(
            "PATH",
            format!(
                "{}:{}",
                bin.display(),
                std::env::var("PATH").unwrap_or_default()
            ),
        )
        .env_remove("MSMD_SOCKET")
        .env_remove("MSMD_CONFIG")
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "a README example failed ({}):\n{text}\n--- the script:\n{script}",
        out.status
    );
}
