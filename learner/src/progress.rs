//! The progress line, one format for both modes: `fairgne train --in-process` prints it after
//! each evaluation from the trainer, the launcher once a second from the learner's metrics.
//!
//! `[mappo τ 0.85 s1] 120000/1000000 env steps (8500/s) | eval: success 1.00 JFI 0.95
//! constraint met 1.00 | λ 2.71 | ETA 0:01:43`

use fairgne_config::TrainConfig;

/// What the line shows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    pub t_env: u64,
    pub t_max: u64,
    pub steps_per_s: f64,
    /// The last evaluation's success, mean F(w_T) and share of episodes that met τ.
    pub success: f64,
    pub jfi: f64,
    pub constraint_sat: f64,
    pub lambda: f64,
}

impl Progress {
    /// The line for a run of `cfg` (its backbone, τ and seed head it).
    pub fn line(&self, cfg: &TrainConfig) -> String {
        let eta = if self.steps_per_s > 1e-9 {
            let s = (self.t_max.saturating_sub(self.t_env) as f64 / self.steps_per_s) as u64;
            format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
        } else {
            "-:--:--".to_string()
        };
        format!(
            "[{} τ {} s{}] {}/{} env steps ({:.0}/s) | eval: success {:.2} JFI {:.2} constraint met {:.2} | λ {:.2} | ETA {eta}",
            cfg.algorithm.kind.name(),
            cfg.dual.tau,
            cfg.run.seed,
            self.t_env,
            self.t_max,
            self.steps_per_s,
            self.success,
            self.jfi,
            self.constraint_sat,
            self.lambda,
        )
    }
}

impl From<(&crate::trainer::EvalMetrics, u64)> for Progress {
    /// An evaluation and the run's t_max.
    fn from((m, t_max): (&crate::trainer::EvalMetrics, u64)) -> Self {
        Progress {
            t_env: m.env_steps,
            t_max,
            steps_per_s: m.env_steps_per_s,
            success: m.success,
            jfi: m.jfi,
            constraint_sat: m.constraint_sat,
            lambda: m.lambda_now,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_line_names_the_backbone_tau_and_the_evaluation() {
        let p = Progress {
            t_env: 120_000,
            t_max: 1_000_000,
            steps_per_s: 8000.0,
            success: 1.0,
            jfi: 0.954,
            constraint_sat: 0.98,
            lambda: 2.714,
        };
        let cfg = TrainConfig::default();
        assert_eq!(
            p.line(&cfg),
            "[qmix τ 0.85 s1] 120000/1000000 env steps (8000/s) | eval: success 1.00 JFI 0.95 constraint met 0.98 | λ 2.71 | ETA 0:01:50"
        );
        let stalled = Progress {
            steps_per_s: 0.0,
            ..p
        };
        assert!(stalled.line(&cfg).ends_with("ETA -:--:--"));
    }
}
