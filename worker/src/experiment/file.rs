//! Experiment files: TOML, each one complete or naming a `base` whose keys it overrides, and
//! `--set key.path=value` overrides on top.
//!
//! The embedded experiments (`worker/experiments/*.toml`, compiled into the binaries) are
//! named by their file stem: `pipeline` with no argument runs `quick`. A file's `base` is one
//! of those names, or a path relative to the file. Tables merge key by key; any other value
//! replaces the base's. The result must be a whole [`Experiment`]: a missing key, an unknown
//! one or a value of the wrong type is an error that names the key and the file that set it.

use super::Experiment;
use anyhow::{Context, Result, bail, ensure};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use toml::{Table, Value};

/// The experiments compiled into the binaries, by name.
pub const EMBEDDED: &[(&str, &str)] = &[
    ("tiny", include_str!("../../experiments/tiny.toml")),
    ("quick", include_str!("../../experiments/quick.toml")),
    ("paper", include_str!("../../experiments/paper.toml")),
    (
        "paper-scaled",
        include_str!("../../experiments/paper-scaled.toml"),
    ),
    ("best", include_str!("../../experiments/best.toml")),
    ("corl2017", include_str!("../../experiments/corl2017.toml")),
    (
        "corl2017-paper",
        include_str!("../../experiments/corl2017-paper.toml"),
    ),
];

/// The key that names a file's base.
const BASE: &str = "base";

/// An experiment read from its files, with what it was read from.
#[derive(Clone, Debug)]
pub struct Loaded {
    /// The experiment's name: its file's stem.
    pub name: String,
    pub experiment: Experiment,
    /// Where each layer came from, base first, then any `--set`.
    pub sources: Vec<String>,
}

/// Where a layer of an experiment came from.
enum Source {
    Embedded(&'static str),
    File(PathBuf),
}

impl Source {
    fn name(&self) -> String {
        match self {
            Source::Embedded(n) => format!("{n} (embedded worker/experiments/{n}.toml)"),
            Source::File(p) => p.display().to_string(),
        }
    }
}

/// An embedded experiment's name, or the path of an experiment file (anything ending in
/// `.toml` or holding a `/`), with `sets` (`key.path=value`) applied on top.
pub fn load_named(name_or_path: &str, sets: &[String]) -> Result<Loaded> {
    if name_or_path.ends_with(".toml") || name_or_path.contains('/') {
        load(Path::new(name_or_path), sets)
    } else {
        load_embedded(name_or_path, sets)
    }
}

/// The embedded experiment `name`, with `sets` applied.
pub fn load_embedded(name: &str, sets: &[String]) -> Result<Loaded> {
    let source = embedded(name)?;
    resolve(name.to_string(), source, sets)
}

/// The experiment file at `path`, with `sets` applied.
pub fn load(path: &Path, sets: &[String]) -> Result<Loaded> {
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .with_context(|| format!("{} names no file", path.display()))?;
    resolve(name, Source::File(path.to_path_buf()), sets)
}

fn embedded(name: &str) -> Result<Source> {
    match EMBEDDED.iter().find(|(n, _)| *n == name) {
        Some((n, _)) => Ok(Source::Embedded(n)),
        None => bail!(
            "'{name}' is not an embedded experiment ({}) nor a .toml file",
            EMBEDDED
                .iter()
                .map(|(n, _)| *n)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

fn read(source: &Source) -> Result<Table> {
    let text = match source {
        Source::Embedded(n) => EMBEDDED
            .iter()
            .find(|(e, _)| e == n)
            .map(|(_, t)| t.to_string())
            .expect("embedded names come from EMBEDDED"),
        Source::File(p) => {
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?
        }
    };
    text.parse::<Table>()
        .map_err(|e| anyhow::anyhow!("{}: {e}", source.name()))
}

/// The layers of `source`, its base's first.
fn layers(source: Source) -> Result<Vec<(String, Table)>> {
    let mut chain = Vec::new();
    let mut next = Some(source);
    while let Some(source) = next.take() {
        ensure!(
            chain.len() < 16,
            "{}: more than 16 bases deep (does a base name itself?)",
            source.name()
        );
        let mut table = read(&source)?;
        next = match table.remove(BASE) {
            None => None,
            Some(Value::String(base)) => Some(base_of(&source, &base)?),
            Some(other) => bail!(
                "{}: base is {other}, not the name or path of an experiment",
                source.name()
            ),
        };
        chain.push((source.name(), table));
    }
    chain.reverse();
    Ok(chain)
}

fn base_of(source: &Source, base: &str) -> Result<Source> {
    match source {
        // An embedded file's base is embedded too.
        Source::Embedded(_) => embedded(base),
        Source::File(p) if base.ends_with(".toml") || base.contains('/') => Ok(Source::File(
            p.parent().unwrap_or(Path::new(".")).join(base),
        )),
        Source::File(_) => embedded(base),
    }
}

/// `into` with `over`'s keys on top: tables merge, everything else replaces.
fn merge(into: &mut Table, over: Table) {
    for (key, value) in over {
        match (into.get_mut(&key), value) {
            (Some(Value::Table(old)), Value::Table(new)) => merge(old, new),
            (_, value) => {
                into.insert(key, value);
            }
        }
    }
}

/// The layer a `--set key.path=value` makes; the value is read as TOML, and as a string where
/// it is not TOML (`--set models.vae.target=frame`).
fn set_layer(set: &str) -> Result<Table> {
    let Some((path, raw)) = set.split_once('=') else {
        bail!("--set {set}: expected key.path=value");
    };
    let keys: Vec<&str> = path.trim().split('.').collect();
    ensure!(
        keys.iter().all(|k| !k.is_empty()) && keys[0] != BASE,
        "--set {set}: '{path}' is not a key path such as evolution.population"
    );
    let value = match format!("v = {raw}").parse::<Table>() {
        Ok(mut t) => t.remove("v").expect("just parsed"),
        Err(_) => Value::String(raw.to_string()),
    };
    let mut table = Table::new();
    let (last, parents) = keys.split_last().expect("split gives one key at least");
    let mut at = &mut table;
    for k in parents {
        at = match at
            .entry(k.to_string())
            .or_insert_with(|| Value::Table(Table::new()))
        {
            Value::Table(t) => t,
            _ => unreachable!("only tables are inserted on the way"),
        };
    }
    at.insert(last.to_string(), value);
    Ok(table)
}

/// Whether `table` holds the key path `path` (dotted).
fn holds(table: &Table, path: &[String]) -> bool {
    match path.split_first() {
        None => true,
        Some((k, rest)) => match table.get(k) {
            Some(Value::Table(t)) => holds(t, rest),
            Some(_) => rest.is_empty(),
            None => false,
        },
    }
}

fn resolve(name: String, source: Source, sets: &[String]) -> Result<Loaded> {
    let mut layers = layers(source)?;
    for set in sets {
        layers.push((format!("--set {set}"), set_layer(set)?));
    }
    let mut merged = Table::new();
    for (_, t) in &layers {
        merge(&mut merged, t.clone());
    }
    let text = toml::to_string(&merged).context("writing the merged experiment")?;
    let de = toml::Deserializer::parse(&text).context("reading the merged experiment")?;
    let experiment: Experiment = serde_path_to_error::deserialize(de).map_err(|e| {
        let path: Vec<String> = e
            .path()
            .iter()
            .map(|s| s.to_string())
            .filter(|s| s != "?")
            .collect();
        let message = e.inner().message().to_string();
        let key = match path.is_empty() {
            true => "the experiment".to_string(),
            false => path.join("."),
        };
        let from = layers
            .iter()
            .rev()
            .find(|(_, t)| !path.is_empty() && holds(t, &path))
            .map_or_else(
                || {
                    layers
                        .iter()
                        .map(|(n, _)| n.as_str())
                        .collect::<Vec<_>>()
                        .join(" + ")
                },
                |(n, _)| n.clone(),
            );
        anyhow::anyhow!("{from}: {key}: {message}")
    })?;
    let sources: Vec<String> = layers.into_iter().map(|(n, _)| n).collect();
    experiment
        .check()
        .with_context(|| format!("the experiment {name} ({})", sources.join(" + ")))?;
    Ok(Loaded {
        name,
        experiment,
        sources,
    })
}

impl Experiment {
    /// The experiment as TOML, every key written out.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("an experiment is plain data")
    }

    /// The SHA-256 of the experiment's canonical JSON.
    pub fn sha256(&self) -> String {
        let json = serde_json::to_vec(self).expect("an experiment is plain data");
        hex::encode(Sha256::digest(json))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err(name: &str, sets: &[&str]) -> String {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        format!("{:#}", load_named(name, &sets).unwrap_err())
    }

    #[test]
    fn every_embedded_experiment_loads_and_round_trips_through_its_toml() {
        for (name, _) in EMBEDDED {
            let loaded = load_embedded(name, &[]).unwrap();
            let text = loaded.experiment.to_toml();
            let back: Experiment = toml::from_str(&text).unwrap();
            assert_eq!(back, loaded.experiment, "{name}");
        }
    }

    #[test]
    fn a_set_overrides_one_key_and_booleans_turn_off() {
        let quick = load_embedded("quick", &[]).unwrap().experiment;
        assert!(quick.evolution.cma.separable);
        let sets = [
            "evolution.cma.separable=false".to_string(),
            "evolution.population=12".to_string(),
            "models.vae.target=frame".to_string(),
        ];
        let full = load_embedded("quick", &sets).unwrap();
        assert!(!full.experiment.evolution.cma.separable);
        assert_eq!(full.experiment.evolution.population, 12);
        assert_eq!(
            full.experiment.models.vae.target,
            model::train_vae::VaeTarget::Frame
        );
        assert_eq!(full.sources.len(), 2 + 3, "{:?}", full.sources);
        assert_ne!(full.experiment.sha256(), quick.sha256());
    }

    #[test]
    fn an_unknown_key_or_a_wrong_type_names_the_key_and_where_it_was_set() {
        let e = err("quick", &["evolution.populaton=3"]);
        assert!(
            e.contains("--set evolution.populaton=3: evolution.populaton: unknown field"),
            "{e}"
        );
        let e = err("quick", &["evolution.population=many"]);
        assert!(
            e.contains("--set evolution.population=many: evolution.population: invalid type"),
            "{e}"
        );
        let e = err("quick", &["evolution.population=1"]);
        assert!(e.contains("evolution.population 1 is too small"), "{e}");
        let e = err("nightly", &[]);
        assert!(e.contains("'nightly' is not an embedded experiment"), "{e}");
        let dir = std::env::temp_dir().join(format!("experiment-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("mine.toml");
        let err_of = |text: &str| {
            std::fs::write(&file, text).unwrap();
            err(file.to_str().unwrap(), &[])
        };
        let at = |key: &str| format!("{}: {key}", file.display());
        let e = err_of("base = \"tiny\"\n[evolution]\ngenerations = \"four\"\n");
        assert!(
            e.contains(&at("evolution.generations: invalid type")),
            "{e}"
        );
        let e = err_of("base = \"tiny\"\n[agent]\ngovernor = 30\n");
        assert!(e.contains(&at("agent.governor: unknown field")), "{e}");
        let e = err_of("base = \"tiny\"\n[agent\n");
        assert!(e.contains(&file.display().to_string()), "{e}");
        // A base by path, relative to the file, then overridden.
        std::fs::write(dir.join("other.toml"), "base = \"mine.toml\"\nseed = 7\n").unwrap();
        std::fs::write(&file, "base = \"tiny\"\n[agent]\ngovernor_kmh = 30\n").unwrap();
        let other = load(&dir.join("other.toml"), &[]).unwrap();
        assert_eq!(other.name, "other");
        assert_eq!(other.experiment.seed, 7);
        assert_eq!(other.experiment.agent.governor_kmh, Some(30.0));
        std::fs::write(&file, "base = \"mine.toml\"\n").unwrap();
        let e = err(file.to_str().unwrap(), &[]);
        assert!(e.contains("more than 16 bases deep"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
