//! Locating the project's shared data (`../shared` beside the checkout, or `$MBF_SHARED`).
//! A user's clone has none: callers skip what needs it and say so.

use std::path::PathBuf;

pub fn shared_dir() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("MBF_SHARED") {
        let p = PathBuf::from(p);
        return p.is_dir().then_some(p);
    }
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared");
    p.is_dir().then_some(p)
}

/// A path inside the shared data, or None (after printing why) when absent.
pub fn shared_path(rel: &str) -> Option<PathBuf> {
    match shared_dir().map(|d| d.join(rel)) {
        Some(p) if p.exists() => Some(p),
        _ => {
            // Written to the real stderr, not eprintln!, so the test harness's output
            // capture does not hide that a test skipped (a failed write there has nowhere to go).
            use std::io::Write;
            let _ = writeln!(
                std::io::stderr(),
                "skipped: shared data `{rel}` not found (set MBF_SHARED or place ../shared)"
            );
            None
        }
    }
}
