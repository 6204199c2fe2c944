//! The service's run folder: the trainer opened from it (fresh, resumed, or started over),
//! the episodes handed on before a restart, the session's epoch, and the files it appends to.

use super::*;

/// The trainer of the run folder (`run::open_trainer`, the rule both modes share): a
/// service restarted with `--resume` before its first checkpoint starts the run over.
pub(super) fn load_trainer(opts: &Options) -> anyhow::Result<(Trainer, bool)> {
    let (trainer, resumed) = open_trainer(
        &opts.run_dir,
        opts.resume,
        opts.config.clone(),
        MissingCheckpoint::StartOver,
    )
    .with_context(|| format!("run folder {}", opts.run_dir.display()))?;
    Ok((trainer, resumed))
}

/// The episodes handed on whole, per actor id (`Assembler::handed_on`), saved with each
/// checkpoint so that exactly-once holds across a restart.
pub(super) const HANDED_ON: &str = "episodes-handed-on.json";

/// What [`HANDED_ON`] holds in `dir`, if it is there.
pub(super) fn read_handed_on(dir: &Path) -> anyhow::Result<Option<HashMap<u32, assemble::Done>>> {
    let path = dir.join(HANDED_ON);
    match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map(Some)
            .with_context(|| format!("reading {}", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// Bumps and returns this run folder's learner epoch.
pub(super) fn next_epoch(dir: &Path) -> anyhow::Result<u64> {
    let path = dir.join(EPOCH_FILE);
    let prev = match std::fs::read_to_string(&path) {
        Ok(s) => s
            .trim()
            .parse::<u64>()
            .with_context(|| format!("{} does not hold a number", path.display()))?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let epoch = prev + 1;
    write_atomic(&path, format!("{epoch}\n").as_bytes())?;
    Ok(epoch)
}

/// The run folder's files the service appends to.
pub(super) struct RunFiles {
    pub(super) epoch: u64,
    pub(super) folder: RunFolder,
    pub(super) episode_log: Option<std::fs::File>,
}

pub(super) fn open_run_files(
    opts: &Options,
    trainer: &Trainer,
    resumed: bool,
) -> anyhow::Result<RunFiles> {
    let dir = &opts.run_dir;
    let folder = RunFolder::open(dir, trainer, resumed)?;
    let epoch = next_epoch(dir)?;
    let append = |p: &Path| {
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(p)
            .with_context(|| format!("opening {}", p.display()))
    };
    Ok(RunFiles {
        epoch,
        folder,
        episode_log: opts.episode_log.as_deref().map(append).transpose()?,
    })
}
