//! Lab units on the command line (docs/README.md, Names and units; docs/cli.md): the
//! parsing is the library's ([`crate::control::reference_text`]); this module adds the
//! CLI's short forms for printing positions and currents.

pub use crate::control::reference::Quantity;
pub use crate::control::reference_text::parse_quantity as parse;

/// A position in lab units: `123.4 um`.
pub fn fmt_position(m: f64) -> String {
    format!("{:.1} um", m * 1e6)
}

/// A current in lab units: `2.345 A`.
pub fn fmt_current(a: f64) -> String {
    format!("{a:.3} A")
}
