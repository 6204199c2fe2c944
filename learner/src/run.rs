//! The run folder, one for both modes (`fairgne train --in-process` and the learner
//! service): `config.toml` (resolved), `metrics.jsonl` (one object per evaluation),
//! `checkpoint.bin` (atomic), `tb/events.out.tfevents.*` (the same numbers and λ per dual
//! update, for TensorBoard). [`open_trainer`] is the one rule for starting a trainer on a
//! folder, [`RunFolder`] the one writer of its files; [`run_in_process`] is the in-process
//! loop, with a progress line per evaluation on stderr.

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
/// `metrics.jsonl` gzipped: how committed results keep a run's metrics (a run writes the
/// plain file; `results/collect-grid.sh` compresses it).
pub const METRICS_GZ: &str = "metrics.jsonl.gz";

/// Which file of `dir` holds its metrics: `metrics.jsonl`, else `metrics.jsonl.gz`; None
/// for neither.
pub fn metrics_file(dir: &Path) -> Option<PathBuf> {
    [METRICS, METRICS_GZ]
        .into_iter()
        .map(|f| dir.join(f))
        .find(|p| p.is_file())
}

/// The text of a metrics file, gunzipped when it is `*.gz`: the one reader of run metrics
/// for the report, the grid runner and `fairgne results`.
pub fn read_metrics_file(path: &Path) -> std::io::Result<String> {
    let bytes = std::fs::read(path)?;
    if path.extension().is_some_and(|e| e == "gz") {
        let mut text = String::new();
        std::io::Read::read_to_string(&mut flate2::read::GzDecoder::new(&bytes[..]), &mut text)?;
        Ok(text)
    } else {
        String::from_utf8(bytes)
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e))
    }
}

/// `path`'s text written back gzipped (deterministically: no name, no time) when `path` is
/// `*.gz`, else plain.
pub fn write_metrics_file(path: &Path, text: &str) -> std::io::Result<()> {
    if path.extension().is_some_and(|e| e == "gz") {
        let mut gz = flate2::GzBuilder::new().write(Vec::new(), flate2::Compression::best());
        gz.write_all(text.as_bytes())?;
        std::fs::write(path, gz.finish()?)
    } else {
        std::fs::write(path, text)
    }
}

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

/// Writes `cfg` as `dir`'s resolved `config.toml` (atomically): the one writer of that file,
/// for the in-process run, the launcher (before the services start) and `--slurm`.
pub fn write_run_config(dir: &Path, cfg: &TrainConfig) -> Result<(), TrainError> {
    write_atomic(&dir.join(CONFIG), cfg.to_toml().as_bytes())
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

/// What `resume` does where the folder has no checkpoint yet.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MissingCheckpoint {
    /// An error: the user asked to continue a run that is not there
    /// (`fairgne train --in-process --resume`).
    Refuse,
    /// Start the run over, with a warning: a service restarted with its first command
    /// (compose's restart policy, the launcher) before its first checkpoint.
    StartOver,
}

/// The one rule for starting a trainer on a run folder: fresh with `cfg` (the folder must
/// not hold a run yet), or with `resume` from its checkpoint, continued with `cfg` or else
/// the folder's own `config.toml` (only `run.t_max` and the thread count may change).
/// Returns the trainer and whether it was resumed (TensorBoard continues its step axis
/// then).
pub fn open_trainer(
    dir: &Path,
    resume: bool,
    cfg: Option<TrainConfig>,
    missing: MissingCheckpoint,
) -> Result<(Trainer, bool), TrainError> {
    let config = |cfg: Option<TrainConfig>| match cfg {
        Some(c) => Ok(c),
        None => read_run_config(dir),
    };
    if resume && missing == MissingCheckpoint::StartOver && !dir.join(CHECKPOINT).exists() {
        let cfg = config(cfg)?;
        tracing::warn!(dir = %dir.display(), "no checkpoint to resume; starting the run fresh");
        let metrics = dir.join(METRICS);
        match std::fs::remove_file(&metrics) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(io(&metrics)(e)),
            _ => {}
        }
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        return Ok((Trainer::new(cfg)?, false));
    }
    check_run_dir(dir, resume)?;
    if resume {
        Ok((resume_trainer(dir, config(cfg)?)?, true))
    } else {
        let cfg = cfg.ok_or_else(|| TrainError::NoConfig(dir.to_path_buf()))?;
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        Ok((Trainer::new(cfg)?, false))
    }
}

/// The files of a run folder, open for writing: the one writer of `metrics.jsonl`, the
/// TensorBoard events and `checkpoint.bin`, for both modes (`config.toml` through
/// [`write_run_config`]).
#[derive(Debug)]
pub struct RunFolder {
    dir: PathBuf,
    metrics: std::fs::File,
    tb: EventWriter,
}

impl RunFolder {
    /// Writes `trainer`'s resolved config and opens `metrics.jsonl` (appending) and the
    /// TensorBoard events, which continue at the trainer's `t_env` when it was `resumed`.
    pub fn open(dir: &Path, trainer: &Trainer, resumed: bool) -> Result<Self, TrainError> {
        write_run_config(dir, &trainer.cfg)?;
        let metrics_path = dir.join(METRICS);
        let metrics = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&metrics_path)
            .map_err(io(&metrics_path))?;
        let tb = EventWriter::create(dir, resumed.then_some(trainer.progress.t_env))
            .map_err(io(&dir.join(TB_DIR)))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            metrics,
            tb,
        })
    }

    /// One evaluation: its line in `metrics.jsonl` (flushed) and its TensorBoard scalars.
    pub fn write_eval(&mut self, m: &EvalMetrics) -> Result<(), TrainError> {
        let path = self.dir.join(METRICS);
        let line = serde_json::to_string(m).expect("metrics serialise");
        writeln!(self.metrics, "{line}").map_err(io(&path))?;
        self.metrics.flush().map_err(io(&path))?;
        self.tb.eval(m).map_err(io(&self.dir.join(TB_DIR)))
    }

    /// λ after the dual update of `version`, seen at env step `t_env`.
    pub fn lambda_update(
        &mut self,
        t_env: u64,
        version: u64,
        lambda: f64,
    ) -> Result<(), TrainError> {
        self.tb
            .lambda_update(t_env, version, lambda)
            .map_err(io(&self.dir.join(TB_DIR)))
    }

    /// Flushes the TensorBoard events (after λ updates written between evaluations).
    pub fn flush_tensorboard(&mut self) -> Result<(), TrainError> {
        self.tb.flush().map_err(io(&self.dir.join(TB_DIR)))
    }

    /// `trainer`'s checkpoint, written atomically.
    pub fn checkpoint(&self, trainer: &Trainer) -> Result<(), TrainError> {
        write_atomic(&self.dir.join(CHECKPOINT), &encode(trainer))
    }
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
    let (mut trainer, resumed) =
        open_trainer(dir, opts.resume, Some(cfg), MissingCheckpoint::Refuse)?;
    let mut folder = RunFolder::open(dir, &trainer, resumed)?;
    let mut out = Vec::new();
    while let Some(m) = trainer.next_eval_unless(&opts.stop) {
        for (t_env, version, lambda) in trainer.take_dual_updates() {
            folder.lambda_update(t_env, version, lambda)?;
        }
        folder.write_eval(&m)?;
        if opts.progress {
            let p = crate::progress::Progress::from((&m, trainer.cfg.run.t_max));
            eprintln!("{}", p.line(&trainer.cfg));
        }
        if trainer.checkpoint_due() {
            folder.checkpoint(&trainer)?;
        }
        out.push(m);
        if opts.stop_after_evals.is_some_and(|n| out.len() as u64 >= n) {
            break;
        }
    }
    if opts.stop.is_requested() && !trainer.done() {
        folder.checkpoint(&trainer)?;
        tracing::info!(
            t_env = trainer.progress.t_env,
            "stopped; checkpoint written"
        );
    }
    Ok(out)
}
