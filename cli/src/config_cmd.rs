//! `fairgne config`: the recipes and built-in configs (`list`), what a name or a file with
//! flags resolves to (`show`), and whether a file is a valid config (`check`).

use std::path::PathBuf;

use anyhow::Context as _;
use fairgne_config::recipe::{RECIPES, Request};
use fairgne_config::{BUILTIN_CONFIGS, TrainConfig};

use crate::flags::RecipeArgs;

#[derive(Debug, clap::Args)]
pub struct ConfigArgs {
    #[command(subcommand)]
    command: ConfigCommand,
}

#[derive(Debug, clap::Subcommand)]
enum ConfigCommand {
    /// Every recipe and built-in config, one line each: what it is.
    List,
    /// The resolved config (TOML) of a name or file, with --algo, --tau, --set applied.
    Show {
        /// A recipe, a built-in config or a TOML file (or give --algo/--formulation).
        spec: Option<String>,
        #[command(flatten)]
        recipe: RecipeArgs,
    },
    /// Whether FILE is a valid training config; says what it trains.
    Check { file: PathBuf },
    /// Every key, its default, its allowed values and who reads it, as Markdown (what
    /// docs/configuration.md is).
    Reference,
}

pub fn run(args: ConfigArgs) -> anyhow::Result<()> {
    match args.command {
        ConfigCommand::List => {
            print!("{}", list());
            Ok(())
        }
        ConfigCommand::Show { spec, recipe } => show(spec, recipe),
        ConfigCommand::Check { file } => check(&file),
        ConfigCommand::Reference => {
            print!("{}", fairgne_config::reference::markdown());
            Ok(())
        }
    }
}

fn list() -> String {
    let mut out = String::from(
        "Recipes (fairgne train --algo A [--formulation F] [--tau T], or --config NAME):\n",
    );
    let width = BUILTIN_CONFIGS
        .iter()
        .map(|(n, _)| n.len())
        .max()
        .unwrap_or(0);
    for r in RECIPES {
        let flags = format!(
            "--algo {} --formulation {}",
            r.algo.name(),
            r.formulation.name()
        );
        out += &format!("  {:<12} {:<42} {}\n", r.name, flags, r.about);
    }
    out += "\nBuilt-in configs (--config NAME; deploy/configs/NAME.toml):\n";
    for (name, text) in BUILTIN_CONFIGS {
        out += &format!("  {name:<width$}  {}\n", about(name, text));
    }
    out
}

/// The first sentence of a built-in's header comment, without its `name: `.
fn about(name: &str, text: &str) -> String {
    let comment: Vec<&str> = text
        .lines()
        .take_while(|l| l.starts_with('#'))
        .map(|l| l.trim_start_matches('#').trim())
        .collect();
    let joined = comment.join(" ");
    let body = joined
        .strip_prefix(&format!("{name}:"))
        .unwrap_or(&joined)
        .trim();
    let end = body.find(". ").map_or(body.len(), |i| i + 1);
    body[..end].to_string()
}

fn show(spec: Option<String>, recipe: RecipeArgs) -> anyhow::Result<()> {
    let mut request: Request = recipe.request();
    if let Some(s) = spec {
        if let Some(c) = &request.config {
            anyhow::bail!("give the config once: `{s}` or --config {c}");
        }
        request.config = Some(s);
    }
    let r = request.resolve(std::path::Path::new("."))?;
    println!("# {} — resolved by fairgne config show", r.label);
    print!("{}", r.config.to_toml());
    Ok(())
}

fn check(file: &std::path::Path) -> anyhow::Result<()> {
    let text =
        std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
    let cfg =
        TrainConfig::from_toml(&text).with_context(|| format!("config {}", file.display()))?;
    let constraint = cfg.constraint_phrase();
    println!(
        "{}: ok — {}, {constraint}, {} env steps, seed {}",
        file.display(),
        cfg.algorithm.kind.name(),
        cfg.run.t_max,
        cfg.run.seed
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn list_names_every_recipe_and_built_in_with_what_it_is() {
        let text = list();
        for r in RECIPES {
            assert!(
                text.contains(r.name) && text.contains(r.about),
                "{}",
                r.name
            );
        }
        for (name, body) in BUILTIN_CONFIGS {
            let a = about(name, body);
            assert!(!a.is_empty() && !a.starts_with(name), "{name}: {a:?}");
            assert!(text.contains(&format!("  {name} ")), "{name}");
        }
    }
}
