//! Progress bars for long work (collection, training, evaluation), hidden when not wanted.

use indicatif::{ProgressBar, ProgressStyle};

/// A bar of `len` units; hidden when `enabled` is false or stderr is not a terminal.
pub fn bar(len: u64, unit: &str, enabled: bool) -> ProgressBar {
    if !enabled || !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    let template = format!("{{spinner}} [{{elapsed_precise}}] {{wide_bar}} {{pos}}/{{len}} {unit} ({{per_sec}}, ETA {{eta}}) {{msg}}");
    bar.set_style(ProgressStyle::with_template(&template).expect("valid template"));
    bar
}
