//! `docs/configuration.md`, generated from the config types themselves: every key the
//! resolved configs write (and the optional ones), its default as [`TrainConfig::default`]
//! writes it, its allowed values as validation itself states them (each key is set to a
//! value outside every range and the refusal's own words are quoted), and which backbone
//! reads it. Nothing here is typed by hand but the keys that are only written when set
//! ([`OPTIONAL`]) and one line per table; a test fails when the page is stale.

use std::fmt::Write as _;

use crate::{AlgorithmKind, TrainConfig};

/// Keys a resolved config writes only when they are set, with a context that makes them
/// apply (merged under the probe) and the value a recipe or example uses.
const OPTIONAL: &[(&str, &str, &str)] = &[
    (
        "dual.delta",
        "[dual]\ncost = \"chance\"\n",
        "0.05 with cost = \"chance\"",
    ),
    ("dual.margin", "[dual]\ncost = \"chance\"\n", "0"),
    (
        "qmix.lr_finish",
        "[qmix]\nlr_anneal_time = 700000\n",
        "none: constant step size",
    ),
    ("run.eval_streams", "", "\"shared\""),
];

/// What each table is, one line.
const TABLES: &[(&str, &str)] = &[
    ("algorithm", "which learner trains the agents"),
    (
        "scenario",
        "the MARLHospital simulator (`shared/design/hospital.md`)",
    ),
    (
        "qmix",
        "QMIX's hyperparameters (EPyMARL's defaults and the paper's Table 2); read when algorithm.kind = \"qmix\"",
    ),
    (
        "ppo",
        "MAPPO's and IPPO's hyperparameters (EPyMARL's); read when algorithm.kind = \"mappo\" or \"ippo\"",
    ),
    (
        "shaping",
        "how the reward is shaped: none, FairSkillMARL's fixed Gini penalty, or Fair-GNE",
    ),
    (
        "dual",
        "the constraint and its multiplier λ; read only with a Fair-GNE shaping.mode",
    ),
    ("run", "run control: length, seed, evaluation, checkpoints"),
];

/// Which backbones read a key of `table`.
fn readers(table: &str) -> &'static str {
    match table {
        "qmix" => "QMIX",
        "ppo" => "MAPPO, IPPO",
        "dual" => "all, with shaping.mode = \"fair_gne\" or \"fair_gne_penalty\"",
        _ => "all",
    }
}

/// Every `(dotted key, value)` of a TOML table, depth first, in the table's order.
fn leaves(prefix: &str, t: &toml::Table, out: &mut Vec<(String, toml::Value)>) {
    for (k, v) in t {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(inner) => leaves(&key, inner, out),
            _ => out.push((key, v.clone())),
        }
    }
}

/// `key = value` as a one-key TOML table.
fn one(key: &str, value: &str) -> toml::Table {
    let (table, leaf) = key.rsplit_once('.').unwrap_or(("", key));
    let text = if table.is_empty() {
        format!("{leaf} = {value}\n")
    } else {
        format!("[{table}]\n{leaf} = {value}\n")
    };
    toml::from_str(&text).expect("a probe is TOML")
}

/// The allowed values of `key` (whose default is `default`) in a config of `kind`, in
/// validation's own words: a value outside every range is set and the refusal quoted.
fn allowed(kind: AlgorithmKind, key: &str, default: &toml::Value, context: &str) -> String {
    let probes: &[&str] = match default {
        toml::Value::Float(_) => &["nan"],
        toml::Value::Integer(_) => &["0", "-1", "4294967295", "4611686018427387904"],
        toml::Value::Boolean(_) => return "true, false".into(),
        toml::Value::String(_) => &["\"__none__\""],
        _ => &[],
    };
    let leaf = key.rsplit('.').next().unwrap_or(key);
    let mut found: Vec<String> = Vec::new();
    let mut unsigned = false;
    for p in probes {
        let mut t = base(kind);
        crate::recipe::merge(&mut t, &toml::from_str(context).expect("a context is TOML"));
        crate::recipe::merge(&mut t, &one(key, p));
        let text = toml::to_string(&t).expect("a table serialises");
        let Err(e) = TrainConfig::from_toml(&text) else {
            continue;
        };
        let msg = e.to_string();
        let range = msg
            .split_once(" must be in ")
            .filter(|(head, _)| head.ends_with(&format!("{leaf}`")) || head.ends_with(leaf))
            .and_then(|(_, r)| r.rsplit_once(", got"))
            .map(|(r, _)| r.to_string());
        let choices = msg
            .split("expected ")
            .nth(1)
            .filter(|_| msg.contains("unknown variant"));
        let found_now = match (range, choices) {
            (Some(r), _) => Some(r),
            (None, Some(c)) => {
                let c = c.lines().next().unwrap_or(c).trim();
                let c = c.strip_prefix("one of ").unwrap_or(c);
                Some(format!("one of {}", c.replace(" or ", ", ")))
            }
            (None, None) => {
                unsigned |= msg.contains("invalid value: integer `-1`");
                None
            }
        };
        if let Some(f) = found_now.filter(|f| !found.contains(f)) {
            found.push(f);
        }
    }
    match (found.is_empty(), unsigned) {
        (false, _) => found.join("; "),
        (true, true) => ">= 0".into(),
        (true, false) => "any".into(),
    }
}

/// A Fair-GNE config of `kind` at every default: what each probe changes one key of.
fn base(kind: AlgorithmKind) -> toml::Table {
    let cfg = TrainConfig {
        algorithm: crate::AlgorithmConfig { kind },
        ..TrainConfig::default()
    };
    toml::from_str(&cfg.to_toml()).expect("a resolved config is TOML")
}

fn cell(v: &toml::Value) -> String {
    format!("`{}`", v.to_string().replace('|', "\\|"))
}

/// The page.
pub fn markdown() -> String {
    let mut rows: Vec<(String, String, String, String)> = Vec::new();
    for kind in [AlgorithmKind::Qmix, AlgorithmKind::Mappo] {
        let mut keys = Vec::new();
        leaves("", &base(kind), &mut keys);
        for (key, value) in keys {
            if rows.iter().any(|r| r.0 == key) {
                continue;
            }
            let table = key.split('.').next().unwrap_or_default().to_string();
            let default = if key == "algorithm.kind" {
                "`\"qmix\"`".into()
            } else {
                cell(&value)
            };
            let range = allowed(kind, &key, &value, "");
            rows.push((key, default, range, table));
        }
    }
    for (key, context, default) in OPTIONAL {
        let kind = if key.starts_with("qmix.") {
            AlgorithmKind::Qmix
        } else {
            AlgorithmKind::Mappo
        };
        let probe = toml::Value::Float(0.0);
        let range = match *key {
            "run.eval_streams" => allowed(kind, key, &toml::Value::String(String::new()), context),
            _ => allowed(kind, key, &probe, context),
        };
        let table = key.split('.').next().unwrap_or_default().to_string();
        rows.push((key.to_string(), (*default).to_string(), range, table));
    }
    let mut out = String::from(
        "# Configuration reference\n\n\
         Generated by `fairgne config reference` from the config types (`config/`, `core/src/dual/config.rs`):\n\
         each key's default as a fresh config writes it, its allowed values in validation's own words,\n\
         and which backbone reads it. A test fails when this page differs from what the code says.\n\
         Set any key in a TOML file (`--config FILE`), with `--set KEY=VALUE`, or in a grid row's `set`;\n\
         `fairgne config show` prints a resolved config, `fairgne config check FILE` validates one.\n",
    );
    for (table, about) in TABLES {
        let _ = write!(
            out,
            "\n## [{table}]\n\n{about}.\n\n| key | default | allowed | read by |\n|---|---|---|---|\n"
        );
        for (key, default, range, _) in rows.iter().filter(|r| r.3 == *table) {
            let _ = writeln!(
                out,
                "| `{key}` | {default} | {} | {} |",
                range.replace('|', "\\|"),
                readers(table)
            );
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// docs/configuration.md is what the code says today (regenerate with
    /// `fairgne config reference > docs/configuration.md`).
    #[test]
    fn the_configuration_page_is_current() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/configuration.md");
        let page = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            page == markdown(),
            "docs/configuration.md is stale: run `fairgne config reference > docs/configuration.md`"
        );
    }

    #[test]
    fn every_key_is_on_the_page_with_its_range() {
        let page = markdown();
        for key in [
            "run.t_max",
            "qmix.lr",
            "ppo.eps_clip",
            "dual.tau",
            "dual.delta",
            "scenario.team",
        ] {
            assert!(page.contains(&format!("| `{key}` |")), "{key}");
        }
        assert!(
            page.contains("| `qmix.lr` | `0.001` | (0, 1] | QMIX |"),
            "{page}"
        );
        assert!(page.contains("| `dual.tau` | `0.85` | (0, 1] |"), "{page}");
        assert!(
            page.contains(
                "| `dual.cost` | `\"stepwise\"` | one of `stepwise`, `terminal`, `chance`"
            ),
            "{page}"
        );
    }
}
