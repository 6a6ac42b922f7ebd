//! `agdo strategies list|show|check|graph|schema`.

use agdo_core::strategy::{self, StrategySource, arms_name};
use agdo_core::{Affordance, vocab};
use anyhow::{Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Where to read strategies from.
#[derive(Args, Clone, Debug)]
pub struct SourceArgs {
    /// Folder of `<category>.yaml` files (default: the strategies built into agdo).
    #[arg(long, value_name = "DIR")]
    pub strategies: Option<PathBuf>,
}

impl SourceArgs {
    pub fn source(&self) -> StrategySource {
        self.strategies.clone().map(StrategySource::Dir).unwrap_or_default()
    }
}

#[derive(Subcommand)]
pub enum StrategiesCmd {
    /// The categories that have a strategy.
    List(SourceArgs),
    /// A category's plans and their steps in execution order.
    Show {
        category: String,
        #[command(flatten)]
        source: SourceArgs,
    },
    /// Validate strategy files or folders (default: ./strategies); exit 1 if any is invalid.
    Check {
        paths: Vec<PathBuf>,
        /// Check prompts against this plugin's vocabulary instead of AGDDO15.
        #[arg(long)]
        plugin: Option<String>,
        /// Weights of that plugin, where it needs them to know its vocabulary.
        #[arg(long)]
        weights: Option<PathBuf>,
    },
    /// Draw a category's step graph.
    Graph {
        category: String,
        #[arg(long, value_enum, default_value = "dot")]
        format: GraphFormat,
        #[command(flatten)]
        source: SourceArgs,
    },
    /// Print the JSON schema of the strategy format.
    Schema,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum GraphFormat {
    Dot,
    Mermaid,
}

pub fn run(cmd: StrategiesCmd) -> Result<ExitCode> {
    match cmd {
        StrategiesCmd::List(src) => {
            let source = src.source();
            for c in source.categories()? {
                let s = source.load(&c)?;
                let plans: Vec<String> =
                    s.plans.iter().map(|p| format!("{} ({} steps)", p.id, p.steps.len())).collect();
                println!("{c:<18} {}", plans.join(", "));
            }
        }
        StrategiesCmd::Show { category, source } => {
            let s = load_category(&source.source(), &category)?;
            println!("{}: {}", s.category, s.description.as_deref().unwrap_or(""));
            for plan in &s.plans {
                println!("\nplan {} (preference {})", plan.id, plan.preference);
                for (i, st) in plan.steps.iter().enumerate() {
                    let mut extra = Vec::new();
                    if st.optional {
                        extra.push("optional".to_owned());
                    }
                    if st.retries > 0 {
                        extra.push(format!("retries {}", st.retries));
                    }
                    if st.min_confidence > 0.0 {
                        extra.push(format!("min confidence {}", st.min_confidence));
                    }
                    if let Some(side) = st.side {
                        extra.push(format!("side {side:?}").to_lowercase());
                    }
                    if !st.after.is_empty() {
                        let after: Vec<&str> = st.after.iter().map(|a| a.as_str()).collect();
                        extra.push(format!("after {}", after.join(", ")));
                    }
                    println!(
                        "  {}. {:<20} {:<16} arms {:<6} regions {} {:<8} {}",
                        i + 1,
                        st.id,
                        st.prompt,
                        arms_name(st.arms),
                        st.regions,
                        format!("{:?}", st.action).to_lowercase(),
                        extra.join("; ")
                    );
                }
            }
        }
        StrategiesCmd::Check { paths, plugin, weights } => return check(paths, plugin, weights),
        StrategiesCmd::Graph { category, format, source } => {
            let s = load_category(&source.source(), &category)?;
            match format {
                GraphFormat::Dot => print!("{}", s.to_dot()),
                GraphFormat::Mermaid => print!("{}", s.to_mermaid()),
            }
        }
        StrategiesCmd::Schema => print!("{}", strategy::schema::json_schema()),
    }
    Ok(ExitCode::SUCCESS)
}

/// Load a category, refusing unknown ones with the list of known ones.
pub fn load_category(source: &StrategySource, category: &str) -> Result<strategy::Strategy> {
    let known = source.categories()?;
    if !known.iter().any(|k| k == category) {
        let hint = vocab::nearest(category, known.iter().map(String::as_str))
            .map(|n| format!(" (did you mean `{n}`?)"))
            .unwrap_or_default();
        anyhow::bail!("unknown category `{category}`{hint}; known categories: {}", known.join(", "));
    }
    Ok(source.load(category)?)
}

fn check(paths: Vec<PathBuf>, plugin: Option<String>, weights: Option<PathBuf>) -> Result<ExitCode> {
    let paths = if paths.is_empty() { vec![PathBuf::from("strategies")] } else { paths };
    let (plugin_name, vocabulary): (String, Vec<Affordance>) = match plugin {
        None => ("agddo15".into(), vocab::agddo15_affordances()),
        Some(name) => {
            let cfg = agdo_core::PluginConfig { weights, ..Default::default() };
            let p = crate::plugins::registry().create(&name, &cfg)?;
            (name, p.vocabulary().to_vec())
        }
    };
    let mut files = Vec::new();
    for p in &paths {
        collect_yaml(p, &mut files).with_context(|| format!("reading {}", p.display()))?;
    }
    let mut bad = 0;
    for f in &files {
        match strategy::load_file(f).and_then(|s| s.check_vocabulary(&plugin_name, &vocabulary).map(|_| s)) {
            Ok(s) => {
                let steps: usize = s.plans.iter().map(|p| p.steps.len()).sum();
                println!("ok      {} ({}: {} plans, {steps} steps)", f.display(), s.category, s.plans.len());
            }
            Err(e) => {
                bad += 1;
                println!("invalid {e}");
            }
        }
    }
    println!("{} files, {} valid, {bad} invalid", files.len(), files.len() - bad);
    Ok(if bad == 0 && !files.is_empty() { ExitCode::SUCCESS } else { ExitCode::FAILURE })
}

fn collect_yaml(path: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    if path.is_dir() {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(path)?.filter_map(|e| e.ok().map(|e| e.path())).collect();
        entries.sort();
        out.extend(entries.into_iter().filter(|p| p.extension().is_some_and(|x| x == "yaml" || x == "yml")));
    } else {
        std::fs::metadata(path)?;
        out.push(path.to_owned());
    }
    Ok(())
}
