//! The one-command pipeline end to end on the tiny preset: every stage, its outputs, and a
//! rerun that skips what is done.

use worker::pipeline::{self, Preset};

#[test]
fn the_tiny_pipeline_runs_every_stage_and_a_rerun_skips_them() {
    let dir = std::env::temp_dir().join(format!("pipeline-tiny-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let preset = Preset::tiny();
    let mut said = Vec::new();
    let report = pipeline::run(&dir, &preset, |l| said.push(l.to_string())).unwrap();
    for stage in [
        "collect",
        "train-vae",
        "encode",
        "train-memory",
        "bundle",
        "evolve",
        "evaluate",
    ] {
        assert!(
            dir.join(format!("{stage}.done")).exists(),
            "{stage} not marked"
        );
        assert!(
            report.timings.iter().any(|(s, _)| s == stage),
            "{stage} not timed"
        );
    }
    // The data set carries the segmentations that the preset's V learns to draw.
    let data = model::dataset::Dataset::open(&dir.join("data")).unwrap();
    assert!(data.array("segmentation").is_some());
    for file in [
        "report/results.json",
        "report/results.md",
        "report/reconstructions.png",
        "evolution/best.json",
        "bundle/manifest.json",
    ] {
        assert!(dir.join(file).exists(), "{file} missing");
    }
    assert!(report.paper_table.contains("| new-town-weather |"));

    let mut again = Vec::new();
    let rerun = pipeline::run(&dir, &preset, |l| again.push(l.to_string())).unwrap();
    assert_eq!(rerun.bundle_hash, report.bundle_hash);
    assert_eq!(rerun.paper_table, report.paper_table);
    assert_eq!(
        again
            .iter()
            .filter(|l| l.ends_with("done already, skipped"))
            .count(),
        7,
        "{again:?}"
    );

    let other = Preset {
        generations: preset.generations + 1,
        ..preset
    };
    let e = pipeline::run(&dir, &other, |_| {}).unwrap_err().to_string();
    assert!(e.contains("other settings"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
