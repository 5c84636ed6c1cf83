//! Progress of long stages: a bar on stderr when it is a terminal; otherwise (cron, systemd,
//! Slurm, `nohup`) a plain line once a minute and at the end, so that an unattended run leaves
//! a log (`MBF_PROGRESS_SECS` sets the interval).

use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

pub struct Progress {
    bar: ProgressBar,
    plain: Option<Mutex<Plain>>,
}

struct Plain {
    stage: String,
    every: Duration,
    /// When and at which position the rate is measured from (a resumed run starts past 0).
    start: Option<(Instant, u64)>,
    /// The last line's time, else the start's.
    last_line: Option<Instant>,
    len: u64,
    pos: u64,
    msg: String,
}

impl Plain {
    fn line(&self, now: Instant) -> String {
        let (t0, p0) = self.start.unwrap_or((now, self.pos));
        let secs = now.duration_since(t0).as_secs_f64();
        let rate = if secs > 0.0 { (self.pos - p0.min(self.pos)) as f64 / secs } else { 0.0 };
        let eta = if rate > 0.0 && self.len > self.pos {
            format!(", ETA {}", hms((self.len - self.pos) as f64 / rate))
        } else {
            String::new()
        };
        let msg = if self.msg.is_empty() { String::new() } else { format!(" {}", self.msg) };
        format!("{}: {}/{} ({rate:.3}/s{eta}){msg}", self.stage, self.pos, self.len)
    }

    /// The line to print now, if one is due.
    fn update(&mut self, now: Instant, end: bool) -> Option<String> {
        self.start.get_or_insert((now, self.pos));
        let since = *self.last_line.get_or_insert(now);
        let due = end || now.duration_since(since) >= self.every;
        due.then(|| {
            self.last_line = Some(now);
            self.line(now)
        })
    }
}

fn hms(secs: f64) -> String {
    let s = secs.round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

pub fn bar(len: u64, stage: &str) -> Progress {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{prefix:>8} [{bar:30}] {pos}/{len} {per_sec} ETA {eta} {msg}")
            .expect("static template")
            .progress_chars("=> "),
    );
    pb.set_prefix(stage.to_owned());
    let plain = (!std::io::stderr().is_terminal()).then(|| {
        let secs = std::env::var("MBF_PROGRESS_SECS").ok().and_then(|s| s.parse().ok()).unwrap_or(60.0f64);
        Mutex::new(Plain {
            stage: stage.to_owned(),
            every: Duration::from_secs_f64(secs.max(0.0)),
            start: None,
            last_line: None,
            len,
            pos: 0,
            msg: String::new(),
        })
    });
    Progress { bar: pb, plain }
}

impl Progress {
    fn plain(&self, end: bool, f: impl FnOnce(&mut Plain)) {
        if let Some(p) = &self.plain {
            let mut p = p.lock().expect("progress state");
            f(&mut p);
            if let Some(line) = p.update(Instant::now(), end) {
                eprintln!("{line}");
            }
        }
    }

    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
        self.plain(false, |p| p.pos += n);
    }

    pub fn set_position(&self, pos: u64) {
        self.bar.set_position(pos);
        self.plain(false, |p| p.pos = pos);
    }

    /// A message shown with the next line (it does not print one itself).
    pub fn set_message(&self, msg: String) {
        if let Some(p) = &self.plain {
            p.lock().expect("progress state").msg.clone_from(&msg);
        }
        self.bar.set_message(msg);
    }

    pub fn inc_length(&self, n: u64) {
        self.bar.inc_length(n);
        if let Some(p) = &self.plain {
            p.lock().expect("progress state").len += n;
        }
    }

    /// Progress that shows nothing (benchmarks).
    pub fn hidden() -> Progress {
        Progress { bar: ProgressBar::hidden(), plain: None }
    }

    pub fn finish_and_clear(&self) {
        self.bar.finish_and_clear();
        self.plain(true, |_| {});
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_lines_come_at_most_once_an_interval_with_rate_and_eta() {
        let mut p = Plain {
            stage: "train".into(),
            every: Duration::from_secs(60),
            start: None,
            last_line: None,
            len: 100,
            pos: 10,
            msg: String::new(),
        };
        let t0 = Instant::now();
        // A resumed run at 10 of 100: nothing until a minute has passed.
        assert!(p.update(t0, false).is_none());
        p.pos = 20;
        assert!(p.update(t0 + Duration::from_secs(30), false).is_none(), "within the minute");
        p.pos = 40;
        p.msg = "loss 0.5".into();
        // 30 steps in 60 s from the start position: 0.5/s, 60 left -> 120 s.
        assert_eq!(
            p.update(t0 + Duration::from_secs(60), false).unwrap(),
            "train: 40/100 (0.500/s, ETA 0:02:00) loss 0.5"
        );
        p.pos = 41;
        assert!(p.update(t0 + Duration::from_secs(61), true).is_some(), "the end always prints");
        assert_eq!(hms(3725.0), "1:02:05");
    }
}
