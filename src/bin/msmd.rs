//! `msmd`: the control daemon.

fn main() {
    eprintln!("msmd: not built yet");
    std::process::exit(1);
}
