//! Progress bars for long stages (drawn on stderr only when it is a terminal).

use indicatif::{ProgressBar, ProgressStyle};

pub fn bar(len: u64, stage: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{prefix:>8} [{bar:30}] {pos}/{len} {per_sec} ETA {eta} {msg}")
            .expect("static template")
            .progress_chars("=> "),
    );
    pb.set_prefix(stage.to_owned());
    pb
}
