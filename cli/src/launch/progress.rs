//! The progress line, read from the learner's metrics endpoint.

use super::*;

pub(super) fn scrape(addr: SocketAddr) -> Option<std::collections::HashMap<String, f64>> {
    use fairgne_service::scrape;
    let page = scrape::http_get(addr, "/metrics", Duration::from_millis(500)).ok()?;
    Some(scrape::parse(&page, "fairgne_learner_"))
}

/// The progress line (`fairgne_learner::progress`, the in-process run's format) scraped
/// from the learner's metrics endpoint once a second; redrawn in place on a terminal, a line
/// every 10 s otherwise, nothing with `--quiet`.
pub(super) struct ProgressLine {
    pub(super) quiet: bool,
    pub(super) tty: bool,
    pub(super) last: Option<(Instant, f64)>,
    pub(super) steps_rate: f64,
    /// Env steps received per transport (shm, grpc): last count and smoothed rate.
    pub(super) by_transport: [(f64, f64); 2],
    pub(super) last_print: Option<Instant>,
    pub(super) last_scrape: Option<Instant>,
}

impl ProgressLine {
    pub(super) fn new(quiet: bool) -> Self {
        Self {
            quiet,
            tty: std::io::stderr().is_terminal(),
            last: None,
            steps_rate: 0.0,
            by_transport: [(0.0, 0.0); 2],
            last_print: None,
            last_scrape: None,
        }
    }

    pub(super) fn show(&mut self, maddr: SocketAddr, cfg: &TrainConfig) {
        let since = |t: Option<Instant>| t.map_or(Duration::MAX, |t| t.elapsed());
        if self.quiet || since(self.last_scrape) < Duration::from_secs(1) {
            return;
        }
        self.last_scrape = Some(Instant::now());
        let Some(m) = scrape(maddr) else {
            return;
        };
        let line = self.line(&m, cfg);
        if self.tty {
            eprint!("\r\x1b[2K{line}");
            let _ = std::io::stderr().flush();
        } else if since(self.last_print) >= Duration::from_secs(10) {
            eprintln!("{line}");
            self.last_print = Some(Instant::now());
        }
    }

    /// Ends the redrawn line (what is printed next starts on a line of its own).
    pub(super) fn end(&self) {
        if self.tty && !self.quiet {
            eprintln!();
        }
    }

    pub(super) fn line(
        &mut self,
        m: &std::collections::HashMap<String, f64>,
        cfg: &TrainConfig,
    ) -> String {
        let g = |k: &str| m.get(k).copied().unwrap_or(0.0);
        let (t_env, t_max) = (g("t_env"), g("t_max"));
        let now = Instant::now();
        let received =
            ["shm", "grpc"].map(|t| g(&format!("env_steps_received_total{{transport=\"{t}\"}}")));
        if let Some((t0, s0)) = self.last {
            let dt = now.duration_since(t0).as_secs_f64().max(1e-3);
            // Smoothed over ~5 scrapes so the line does not jitter.
            let a = 0.3;
            self.steps_rate = a * ((t_env - s0) / dt) + (1.0 - a) * self.steps_rate;
            for (slot, &n) in self.by_transport.iter_mut().zip(&received) {
                slot.1 = a * ((n - slot.0) / dt) + (1.0 - a) * slot.1;
            }
        }
        for (slot, &n) in self.by_transport.iter_mut().zip(&received) {
            slot.0 = n;
        }
        self.last = Some((now, t_env));
        let line = fairgne_learner::progress::Progress {
            t_env: t_env as u64,
            t_max: t_max as u64,
            steps_per_s: self.steps_rate,
            success: g("eval{stat=\"success\"}"),
            jfi: g("eval{stat=\"jfi\"}"),
            constraint_sat: g("eval{stat=\"constraint_sat\"}"),
            lambda: g("lambda"),
        }
        .line(cfg);
        // Remote actors (the learner's --grpc-addr): the actors and steps of each transport.
        let remote = g("actors{transport=\"grpc\"}");
        if remote > 0.0 {
            format!(
                "{line} | actors shm {} ({:.0}/s) grpc {} ({:.0}/s)",
                g("actors{transport=\"shm\"}") as u64,
                self.by_transport[0].1,
                remote as u64,
                self.by_transport[1].1
            )
        } else {
            line
        }
    }
}

/// Whether metrics.jsonl ends with the evaluation at t_max (the learner finished, rather
/// than being stopped by someone else's signal).
pub(super) fn reached_t_max(metrics: &Path, t_max: u64) -> bool {
    let text = std::fs::read_to_string(metrics).unwrap_or_default();
    text.lines()
        .last()
        .and_then(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .and_then(|v| v.get("env_steps").and_then(|x| x.as_u64()))
        .is_some_and(|s| s >= t_max)
}
