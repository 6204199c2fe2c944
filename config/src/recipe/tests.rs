use std::path::{Path, PathBuf};

use super::*;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn request(algo: AlgorithmKind, formulation: Formulation, tau: Option<f64>) -> Request {
    Request {
        algo: Some(algo),
        formulation: Some(formulation),
        tau,
        ..Request::default()
    }
}

fn resolve(r: &Request) -> TrainConfig {
    r.resolve(Path::new(".")).unwrap().config
}

/// A committed run's resolved config, with the keys a grid sets per cell (seed, threads)
/// taken from `cfg`.
fn committed(path: &Path, cfg: &TrainConfig) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut c = TrainConfig::from_toml(&text).unwrap();
    c.run.seed = cfg.run.seed;
    c.qmix.threads = cfg.qmix.threads;
    c.to_toml()
}

#[test]
fn every_backbone_and_formulation_has_one_recipe_whose_base_is_built_in() {
    for algo in [
        AlgorithmKind::Qmix,
        AlgorithmKind::Mappo,
        AlgorithmKind::Ippo,
    ] {
        for f in Formulation::ALL {
            let n = RECIPES
                .iter()
                .filter(|r| r.algo == algo && r.formulation == f)
                .count();
            assert_eq!(n, 1, "{} {}", algo.name(), f.name());
            let r = Recipe::of(algo, f);
            let cfg = resolve(&request(algo, f, None));
            assert_eq!(cfg.algorithm.kind, algo, "{}", r.name);
            assert_eq!(
                cfg.shaping.uses_dual(),
                f != Formulation::None,
                "{}",
                r.name
            );
            // The recipe's name is a --config name resolving to the same config.
            let by_name = Request {
                config: Some(r.name.into()),
                ..Request::default()
            };
            assert_eq!(resolve(&by_name), cfg, "{}", r.name);
        }
    }
}

/// `--algo A --tau T` is exactly results/constraint's result row of A at T (the configs
/// those runs wrote, made before recipes existed), for every A and T there.
#[test]
fn the_constraint_recipes_are_the_result_rows_of_results_constraint() {
    let rows = [
        (AlgorithmKind::Qmix, "qmix-lr-decay-margin-target-100"),
        (AlgorithmKind::Mappo, "mappo-margin"),
        (AlgorithmKind::Ippo, "ippo-margin"),
    ];
    for (algo, row) in rows {
        for tau in [0.55, 0.65, 0.75, 0.85] {
            let cfg = resolve(&request(algo, Formulation::Constraint, Some(tau)));
            for seed in 1..=3 {
                let path = repo().join(format!(
                    "results/constraint/runs/{row}-tau-{tau}/s{seed}/config.toml"
                ));
                let mut want = cfg.clone();
                want.run.seed = seed;
                assert_eq!(
                    committed(&path, &want),
                    want.to_toml(),
                    "{}",
                    path.display()
                );
            }
        }
    }
}

/// `--formulation paper --tau T` is the built-in the paper's rows resolve to today, and every
/// old built-in name resolves to the config its committed runs were made with.
#[test]
fn the_paper_recipes_and_the_old_names_resolve_as_before_byte_for_byte() {
    for (tau, name) in [
        (0.55, "fair-gne-tau-0.55"),
        (0.65, "fair-gne-tau-0.65"),
        (0.75, "fair-gne-tau-0.75"),
        (0.85, "fair-gne-tau-0.85"),
    ] {
        let cfg = resolve(&request(AlgorithmKind::Qmix, Formulation::Paper, Some(tau)));
        let old = TrainConfig::from_toml(builtin(name).unwrap()).unwrap();
        assert_eq!(cfg.to_toml(), old.to_toml(), "{name}");
    }
    for (algo, name) in [
        (AlgorithmKind::Mappo, "mappo-fair-gne-tau-0.85"),
        (AlgorithmKind::Ippo, "ippo-fair-gne-tau-0.85"),
    ] {
        let cfg = resolve(&request(algo, Formulation::Paper, Some(0.85)));
        let old = TrainConfig::from_toml(builtin(name).unwrap()).unwrap();
        assert_eq!(cfg.to_toml(), old.to_toml(), "{name}");
    }
    // The committed grids' resolved configs (written by the code before recipes).
    let mut checked = 0;
    for dir in [
        "results/paper-table1/runs/configs",
        "results/ppo-backbones/runs/configs",
    ] {
        for entry in std::fs::read_dir(repo().join(dir)).unwrap() {
            let path = entry.unwrap().path();
            let name = path.file_stem().unwrap().to_str().unwrap().to_string();
            let mut cfg = resolve(&Request {
                config: Some(name.clone()),
                ..Request::default()
            });
            let text = std::fs::read_to_string(&path).unwrap();
            let old = TrainConfig::from_toml(&text).unwrap();
            // A grid may set its own t_max; nothing else differs.
            cfg.run.t_max = old.run.t_max;
            assert_eq!(committed(&path, &cfg), cfg.to_toml(), "{name}");
            checked += 1;
        }
    }
    assert_eq!(checked, 11);
    for (name, text) in BUILTIN_CONFIGS {
        let cfg = resolve(&Request {
            config: Some((*name).into()),
            ..Request::default()
        });
        assert_eq!(
            cfg.to_toml(),
            TrainConfig::from_toml(text).unwrap().to_toml(),
            "{name}"
        );
    }
}

#[test]
fn the_default_is_mappo_keeping_the_constraint_at_085_for_1m_steps() {
    let r = Request::default().resolve(Path::new(".")).unwrap();
    assert_eq!(r.label, "mappo-fair-tau-0.85");
    let c = r.config;
    assert_eq!(c.algorithm.kind, AlgorithmKind::Mappo);
    assert_eq!((c.dual.tau, c.run.t_max), (0.85, 1_000_000));
    assert_eq!(c.dual.cost, fairgne_core::constraint::CostKind::Chance);
    assert_eq!(
        c.ppo.constraint_shaping,
        crate::ConstraintShaping::Advantage
    );
}

#[test]
fn set_overrides_any_key_with_toml_values_and_bare_words() {
    let o = |s: &str| s.parse::<Override>().unwrap();
    let r = Request {
        algo: Some(AlgorithmKind::Qmix),
        tau: Some(0.7),
        set: vec![
            o("dual.eta=0.02"),
            o("run.eval_episodes = 20"),
            o("dual.rule.kind=projected"),
        ],
        ..Request::default()
    }
    .resolve(Path::new("."))
    .unwrap();
    assert_eq!(r.label, "qmix-fair-tau-0.7");
    assert_eq!((r.config.dual.eta, r.config.dual.tau), (0.02, 0.7));
    assert_eq!(r.config.run.eval_episodes, 20);
    assert_eq!(o("dual.cost=\"chance\"").value, o("dual.cost=chance").value);
}

#[test]
fn bad_requests_name_the_flag_and_the_fix() {
    let err = |r: Request| r.resolve(Path::new(".")).unwrap_err().to_string();
    let o = |s: &str| s.parse::<Override>().unwrap();
    let e = err(Request {
        set: vec![o("qmix.lr=2.0")],
        algo: Some(AlgorithmKind::Qmix),
        ..Request::default()
    });
    assert_eq!(e, "--set qmix.lr=2.0: `qmix.lr` must be in (0, 1], got 2");
    let e = err(Request {
        set: vec![o("dual.bogus=1")],
        ..Request::default()
    });
    assert!(
        e.starts_with("--set dual.bogus=1: ") && e.contains("unknown field `bogus`"),
        "{e}"
    );
    let e = err(Request {
        tau: Some(1.5),
        ..Request::default()
    });
    assert!(e.starts_with("--tau 1.5: ") && e.contains("(0, 1]"), "{e}");
    let e = err(Request {
        tau: Some(0.7),
        formulation: Some(Formulation::None),
        ..Request::default()
    });
    assert!(
        e.contains("--tau 0.7") && e.contains("no constraint"),
        "{e}"
    );
    let e = err(Request {
        config: Some("qmix".into()),
        algo: Some(AlgorithmKind::Mappo),
        ..Request::default()
    });
    assert!(e.contains("--algo") && e.contains("--config qmix"), "{e}");
    let e = err(Request {
        config: Some("fair-gne-tau-0.75.toml".into()),
        ..Request::default()
    });
    assert!(
        e.ends_with("did you mean `--config fair-gne-tau-0.75`?"),
        "{e}"
    );
    let e = err(Request {
        config: Some("mappo-fair-gne".into()),
        ..Request::default()
    });
    assert!(
        e.starts_with("no recipe, built-in config or file is called `mappo-fair-gne`")
            && e.contains("mappo-fair,")
            && e.contains("fairgne config list"),
        "{e}"
    );
    for bad in ["dual.tau", "=3", "dual..tau=1", "a.b=[1,", "x=1.2.3"] {
        let e = bad.parse::<Override>().unwrap_err();
        assert!(e.contains(bad), "{bad}: {e}");
    }
}
