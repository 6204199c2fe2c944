//! What the actor needs of the run's config: the scenario, the seed and the γ the episode
//! summaries are discounted with before the coordinator has said otherwise.
//!
//! The actor reads the same resolved `config.toml` every service of a run gets, through the
//! one schema (`fairgne_config::TrainConfig`: every key checked, every range named), and
//! keeps its share: `[scenario]`, `run.seed`, `dual.gamma`.

use std::path::Path;

use anyhow::{Context, bail};
use fairgne_config::TrainConfig;
use fairgne_hospital::Scenario;

/// The actor's share of the run config.
#[derive(Debug, Clone, PartialEq)]
pub struct ActorConfig {
    pub scenario: Scenario,
    pub seed: u64,
    /// γ for `ConstraintAccumulator` until the coordinator's `WatchLambda` sends its own.
    pub gamma: f64,
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self::from(&TrainConfig::default())
    }
}

impl From<&TrainConfig> for ActorConfig {
    fn from(c: &TrainConfig) -> Self {
        Self {
            scenario: c.scenario,
            seed: c.run.seed,
            gamma: c.dual.gamma,
        }
    }
}

fn read(path: &Path) -> anyhow::Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))
}

impl ActorConfig {
    /// `config`: a training config; `scenario`: a scenario file — a bare scenario table or
    /// one with a `[scenario]` section — that replaces the config's scenario.
    pub fn load(config: Option<&Path>, scenario: Option<&Path>) -> anyhow::Result<Self> {
        let mut out = match config {
            Some(path) => {
                let cfg = TrainConfig::from_toml(&read(path)?)
                    .with_context(|| format!("{}", path.display()))?;
                Self::from(&cfg)
            }
            None => Self::default(),
        };
        if let Some(path) = scenario {
            let mut table = read(path)?
                .parse::<toml::Table>()
                .with_context(|| format!("{} is not valid TOML", path.display()))?;
            let value = match table.remove("scenario") {
                Some(s) if table.is_empty() => s,
                Some(_) => bail!(
                    "{}: a scenario file holds either the scenario's keys or one [scenario] \
                     table, not both",
                    path.display()
                ),
                None => toml::Value::Table(table),
            };
            let sc: Scenario = value
                .try_into()
                .with_context(|| format!("{}: [scenario]", path.display()))?;
            sc.validate()
                .with_context(|| format!("{}: [scenario]", path.display()))?;
            out.scenario = sc;
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(name: &str, text: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("fairgne-actor-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn reads_the_actors_share_of_a_training_config() {
        let p = file(
            "train.toml",
            "[scenario]\nextras = false\nepisode_limit = 30\n[run]\nseed = 42\nt_max = 5\n\
             [dual]\ngamma = 0.9\ntau = 0.5\n[qmix]\nbatch_size = 8\n",
        );
        let c = ActorConfig::load(Some(&p), None).unwrap();
        assert_eq!(c.seed, 42);
        assert_eq!(c.gamma, 0.9);
        assert!(!c.scenario.extras);
        assert_eq!(c.scenario.episode_limit, 30);
        assert_eq!(c.scenario.obs_dim(), 58);
        // Defaults when nothing is given.
        assert_eq!(
            ActorConfig::load(None, None).unwrap(),
            ActorConfig::default()
        );
    }

    #[test]
    fn scenario_files_bare_or_sectioned_override_the_config() {
        let cfg = file("t2.toml", "[scenario]\nepisode_limit = 30\n");
        let bare = file("s1.toml", "episode_limit = 20\n");
        let sectioned = file("s2.toml", "[scenario]\nepisode_limit = 10\n");
        let c = ActorConfig::load(Some(&cfg), Some(&bare)).unwrap();
        assert_eq!(c.scenario.episode_limit, 20);
        let c = ActorConfig::load(None, Some(&sectioned)).unwrap();
        assert_eq!(c.scenario.episode_limit, 10);
        let both = file("s3.toml", "episode_limit = 5\n[scenario]\nextras = false\n");
        let err = format!("{:#}", ActorConfig::load(None, Some(&both)).unwrap_err());
        assert!(err.contains("not both"), "{err}");
    }

    #[test]
    fn refusals_name_the_key() {
        let unknown = file("u.toml", "[scenario]\nepisode_limt = 3\n");
        let err = format!("{:#}", ActorConfig::load(Some(&unknown), None).unwrap_err());
        assert!(
            err.contains("[scenario]") && err.contains("episode_limt"),
            "{err}"
        );
        let invalid = file("i.toml", "[scenario]\nepisode_limit = 0\n");
        let err = format!("{:#}", ActorConfig::load(Some(&invalid), None).unwrap_err());
        assert!(err.contains("episode_limit"), "{err}");
        let seed = file("seed.toml", "[run]\nseed = -1\n");
        let err = format!("{:#}", ActorConfig::load(Some(&seed), None).unwrap_err());
        assert!(err.contains("run.seed"), "{err}");
        let gamma = file("g.toml", "[dual]\ngamma = 1.5\n");
        let err = format!("{:#}", ActorConfig::load(Some(&gamma), None).unwrap_err());
        assert!(
            err.contains("dual.gamma must be in (0, 1], got 1.5"),
            "{err}"
        );
        // The whole config is the one schema's: a learner key the actor does not use is
        // still checked (it was passed over when the actor parsed its share by hand).
        let learner_key = file("q.toml", "[qmix]\nanything = 1\n");
        let err = format!(
            "{:#}",
            ActorConfig::load(Some(&learner_key), None).unwrap_err()
        );
        assert!(err.contains("anything"), "{err}");
        let missing = std::path::Path::new("/nonexistent/fairgne.toml");
        let err = format!("{:#}", ActorConfig::load(Some(missing), None).unwrap_err());
        assert!(err.contains("reading /nonexistent/fairgne.toml"), "{err}");
    }
}
