//! The run folder of an in-process training run:
//! `config.toml` (resolved), `metrics.jsonl` (one object per evaluation),
//! `checkpoint.bin` (atomic), `tb/events.out.tfevents.*` (the same numbers and λ per dual
//! update, for TensorBoard), and a progress line per evaluation on stderr.

use std::io::Write;
use std::path::{Path, PathBuf};

use fairgne_core::shutdown::Shutdown;

use crate::TrainError;
use crate::checkpoint::{decode, encode, write_atomic};
use crate::tensorboard::{EventWriter, TB_DIR};
use crate::trainer::{EvalMetrics, Trainer};
use fairgne_config::TrainConfig;

#[derive(Debug, Clone)]
pub struct RunOptions {
    pub dir: PathBuf,
    /// Continue from `dir/checkpoint.bin`.
    pub resume: bool,
    /// A label for the progress line (the config's name).
    pub label: String,
    /// Print the progress line on stderr.
    pub progress: bool,
    /// End this session after this many evaluations, as an interruption would
    /// (time-boxed sessions, and tests of resume).
    pub stop_after_evals: Option<u64>,
    /// Requested (SIGINT/SIGTERM): the run stops between two training episodes and writes
    /// a checkpoint, so `--resume` continues it exactly.
    pub stop: Shutdown,
}

pub const CHECKPOINT: &str = "checkpoint.bin";
pub const METRICS: &str = "metrics.jsonl";
pub const CONFIG: &str = "config.toml";

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |e| TrainError::Io {
        path: path.to_path_buf(),
        error: e,
    }
}

/// The resolved config a resumable run folder was started with.
pub fn read_run_config(dir: &Path) -> Result<TrainConfig, TrainError> {
    let path = dir.join(CONFIG);
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    Ok(TrainConfig::from_toml(&text)?)
}

/// The one rule for a run folder: `--resume` needs its checkpoint; a fresh run refuses a
/// folder that already holds one (metrics or a checkpoint).
pub fn check_run_dir(dir: &Path, resume: bool) -> Result<(), TrainError> {
    if resume {
        if !dir.join(CHECKPOINT).is_file() {
            return Err(TrainError::NoCheckpoint(dir.to_path_buf()));
        }
    } else if dir.join(METRICS).exists() || dir.join(CHECKPOINT).exists() {
        return Err(TrainError::RunDirInUse(dir.to_path_buf()));
    }
    Ok(())
}

/// The trainer of `dir`'s checkpoint, continued with `cfg` (which may only change
/// `run.t_max` and the thread count); `metrics.jsonl` is cut back to the evaluations the
/// checkpoint has seen, since those after it are done again.
pub fn resume_trainer(dir: &Path, cfg: TrainConfig) -> Result<Trainer, TrainError> {
    let ckpt = dir.join(CHECKPOINT);
    let metrics_path = dir.join(METRICS);
    let bytes = std::fs::read(&ckpt).map_err(io(&ckpt))?;
    let t = decode(&bytes, cfg)?;
    let text = std::fs::read_to_string(&metrics_path).unwrap_or_default();
    let kept: Vec<&str> = text.lines().take(t.progress.evals as usize).collect();
    if (kept.len() as u64) < t.progress.evals {
        return Err(TrainError::Checkpoint(format!(
            "{} has {} evaluations, the checkpoint was written after {}",
            metrics_path.display(),
            kept.len(),
            t.progress.evals
        )));
    }
    let mut s = kept.join("\n");
    if !s.is_empty() {
        s.push('\n');
    }
    write_atomic(&metrics_path, s.as_bytes())?;
    tracing::info!(dir = %dir.display(), t_env = t.progress.t_env, updates = t.updates(), "resumed");
    Ok(t)
}

/// Trains to `cfg.run.t_max`, writing the run folder as it goes; returns every
/// evaluation of this session.
pub fn run_in_process(cfg: TrainConfig, opts: &RunOptions) -> Result<Vec<EvalMetrics>, TrainError> {
    let dir = &opts.dir;
    let ckpt = dir.join(CHECKPOINT);
    let metrics_path = dir.join(METRICS);
    check_run_dir(dir, opts.resume)?;
    let mut trainer = if opts.resume {
        resume_trainer(dir, cfg.clone())?
    } else {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        Trainer::new(cfg.clone())?
    };
    write_atomic(&dir.join(CONFIG), trainer.cfg.to_toml().as_bytes())?;
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(io(&metrics_path))?;
    let tb_dir = dir.join(TB_DIR);
    let mut tb = EventWriter::create(dir, opts.resume.then_some(trainer.progress.t_env))
        .map_err(io(&tb_dir))?;
    let mut out = Vec::new();
    while let Some(m) = trainer.next_eval_unless(&opts.stop) {
        let line = serde_json::to_string(&m).expect("metrics serialise");
        writeln!(metrics, "{line}").map_err(io(&metrics_path))?;
        metrics.flush().map_err(io(&metrics_path))?;
        for (version, lambda) in trainer.take_dual_updates() {
            tb.lambda_update(version, lambda).map_err(io(&tb_dir))?;
        }
        tb.eval(&m).map_err(io(&tb_dir))?;
        if opts.progress {
            eprintln!("{}", progress_line(&opts.label, &trainer, &m));
        }
        if trainer.checkpoint_due() {
            write_atomic(&ckpt, &encode(&trainer))?;
        }
        out.push(m);
        if opts.stop_after_evals.is_some_and(|n| out.len() as u64 >= n) {
            break;
        }
    }
    if opts.stop.is_requested() && !trainer.done() {
        write_atomic(&ckpt, &encode(&trainer))?;
        tracing::info!(
            t_env = trainer.progress.t_env,
            "stopped; checkpoint written"
        );
    }
    Ok(out)
}

fn progress_line(label: &str, t: &Trainer, m: &EvalMetrics) -> String {
    format!(
        "[{label} s{}] t_env {}/{} ep {} upd {} | eval success {:.2} jfi {:.2} csat {:.2} kkt {:.2} ret {:.1} len {:.1} | λ {:.2} (v{}) ε {:.2} train success {:.2} jfi {:.2} | {:.0} upd/s {:.0} steps/s {:.0}s",
        t.cfg.run.seed,
        m.env_steps,
        t.cfg.run.t_max,
        m.episodes,
        m.updates,
        m.success,
        m.jfi,
        m.constraint_sat,
        m.kkt_sat,
        m.ret,
        m.length,
        m.lambda,
        m.lambda_version,
        m.epsilon,
        m.train_success,
        m.train_jfi,
        m.updates_per_s,
        m.env_steps_per_s,
        m.wall_s
    )
}
