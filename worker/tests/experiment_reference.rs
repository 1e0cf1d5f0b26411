//! docs/experiment-reference.md names every key of the experiment type, and no key it does not
//! have.

use std::collections::BTreeSet;

/// Every key path of `value`'s tree, tables' own paths left out.
fn keys(prefix: &str, value: &toml::Value, out: &mut BTreeSet<String>) {
    match value {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let path = match prefix {
                    "" => k.clone(),
                    p => format!("{p}.{k}"),
                };
                keys(&path, v, out);
            }
        }
        _ => {
            out.insert(prefix.to_string());
        }
    }
}

#[test]
fn the_reference_names_every_key_and_only_those() {
    // With every optional key given, the serialised experiment holds every key there is.
    let sets: Vec<String> = [
        "evolution.controller.subspace=8",
        "evolution.fitness.max_steps=300",
        "evolution.fitness.governor_kmh=30.0",
        "ensemble.select=1",
        "agent.governor_kmh=30.0",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let full = worker::experiment::load_embedded("paper", &sets).unwrap();
    let tree: toml::Value = toml::from_str(&full.experiment.to_toml()).unwrap();
    let mut want = BTreeSet::new();
    keys("", &tree, &mut want);
    let page = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/experiment-reference.md"),
    )
    .unwrap();
    let documented: BTreeSet<String> = page
        .lines()
        .filter_map(|l| l.strip_prefix("| `"))
        .filter_map(|l| l.split('`').next())
        .map(str::to_string)
        .collect();
    let missing: Vec<_> = want.difference(&documented).collect();
    let extra: Vec<_> = documented.difference(&want).collect();
    assert!(missing.is_empty(), "keys not in the reference: {missing:?}");
    assert!(
        extra.is_empty(),
        "the reference names keys there are not: {extra:?}"
    );
}
