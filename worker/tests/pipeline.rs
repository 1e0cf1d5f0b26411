//! The one-command pipeline end to end on the tiny experiment: every stage, its outputs, a
//! rerun that skips what is done, a changed experiment that reruns only what it touches, and
//! an ensemble grown on the same run.

use worker::experiment::{self, Loaded};
use worker::pipeline::{self, RunOptions};

/// The tiny experiment with `sets` on top.
fn tiny(sets: &[&str]) -> Loaded {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    experiment::load_embedded("tiny", &sets).unwrap()
}

fn run(dir: &std::path::Path, loaded: &Loaded, said: &mut Vec<String>) -> pipeline::PipelineReport {
    pipeline::run(dir, loaded, &RunOptions::default(), |l| {
        said.push(l.to_string())
    })
    .unwrap()
}

#[test]
fn the_tiny_pipeline_runs_every_stage_and_a_rerun_skips_them() {
    let dir = std::env::temp_dir().join(format!("pipeline-tiny-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let preset = tiny(&[]);
    let mut said = Vec::new();
    let report = run(&dir, &preset, &mut said);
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
        "experiment.toml",
        "run.json",
        "bundle/manifest.json",
    ] {
        assert!(dir.join(file).exists(), "{file} missing");
    }
    assert!(report.paper_table.contains("| new-town-weather |"));
    let single_run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report/results.json")).unwrap())
            .unwrap();
    let single_run_episodes = single_run["episodes"].clone();
    // The controller file says how far its mean moved from the origin and how far a blind
    // selection would have moved it.
    let best: coordinator::BestFile = support::read_json(&dir.join("evolution/best.json")).unwrap();
    // It names the bundle it was evolved against, and a reader with another one refuses it.
    let bundle_dir = dir.join("bundle");
    let sha = coordinator::service::bundle::hash_path(&bundle_dir).unwrap();
    assert_eq!(best.bundle_sha256, sha);
    let bundle = model::Bundle::load(&bundle_dir).unwrap();
    let other = coordinator::BestFile {
        bundle_sha256: "0".repeat(64),
        ..best.clone()
    };
    let elsewhere = dir.join("elsewhere.json");
    other.write(&elsewhere).unwrap();
    let e = worker::controller::read_parameters(&elsewhere, &bundle, &bundle_dir)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&format!("not on {} ({sha})", bundle_dir.display())),
        "{e}"
    );
    let drift = best.drift.expect("best.json measures the drift");
    let norm = best.parameters.iter().map(|p| p * p).sum::<f64>().sqrt();
    assert!((drift.moved - norm).abs() < 1e-9 * norm.max(1.0), "{drift}");
    assert!(drift.blind > 0.0, "{drift}");
    assert!(
        said.iter()
            .any(|l| l.contains("a blind selection would have moved it")),
        "{said:?}"
    );

    let mut again = Vec::new();
    let rerun = run(&dir, &preset, &mut again);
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
    assert!(rerun.ran.is_empty(), "{:?}", rerun.ran);
    // The run directory keeps the experiment as resolved, which loads back as it was.
    let kept = experiment::load(&dir.join("experiment.toml"), &[]).unwrap();
    assert_eq!(kept.experiment, preset.experiment);
    let record: pipeline::RunRecord = support::read_json(&dir.join("run.json")).unwrap();
    assert_eq!(record.experiment_sha256, preset.experiment.sha256());

    // More generations: the data, V, M and the bundle are kept; the evolution and the
    // evaluation run again, and the log says why.
    let longer = tiny(&["evolution.generations=4"]);
    let mut changed = Vec::new();
    let report4 = run(&dir, &longer, &mut changed);
    assert_eq!(report4.ran, ["evolve", "evaluate"], "{changed:?}");
    assert!(
        changed.contains(
            &"[evolve] the experiment changed (evolution.generations 3 -> 4): running again"
                .to_string()
        ),
        "{changed:?}"
    );
    assert!(
        changed.contains(&"[evaluate] evolve changed: running again".to_string()),
        "{changed:?}"
    );
    assert_eq!(report4.bundle_hash, report.bundle_hash);
    let best4: coordinator::BestFile =
        support::read_json(&dir.join("evolution/best.json")).unwrap();
    assert_eq!(best4.generations, 4);
    // Back to three generations: run again, to the very controller of the first run.
    let back = run(&dir, &preset, &mut Vec::new());
    assert_eq!(back.ran, ["evolve", "evaluate"]);
    let best3: coordinator::BestFile =
        support::read_json(&dir.join("evolution/best.json")).unwrap();
    assert_eq!(best3.parameters, best.parameters);
    assert_eq!(back.paper_table, report.paper_table);

    // Growing the ensemble keeps the first evolution, evolves a second member with a seed of
    // its own, and evaluates the average of the two.
    let two = tiny(&["ensemble.members=2"]);
    let mut grown = Vec::new();
    let ensemble = run(&dir, &two, &mut grown);
    assert!(
        grown.contains(&"[evolve] done already, skipped".to_string()),
        "{grown:?}"
    );
    assert!(grown.contains(&"[evolve-2] ...".to_string()), "{grown:?}");
    assert!(grown.contains(&"[evaluate] ...".to_string()), "{grown:?}");
    // Each member is then scored alone; the first is the controller the single run evaluated,
    // so its episodes come out as they did then.
    for k in 1..=2 {
        for stage in ["validate-member", "evaluate-member"] {
            let line = format!("[{stage}-{k}] ...");
            assert!(grown.contains(&line), "{grown:?}");
        }
        let name = if k == 1 {
            "evolution".to_string()
        } else {
            format!("evolution-{k}")
        };
        assert!(dir.join(name).join("validation.json").exists());
    }
    assert!(dir.join("report/validation.json").exists());
    let episodes = |f: &str| -> serde_json::Value {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join(f)).unwrap()).unwrap();
        v["episodes"].clone()
    };
    assert_eq!(
        episodes("evolution/report/results.json"),
        single_run_episodes
    );
    let table = ensemble.members_table.as_deref().expect("a members table");
    assert!(
        table.starts_with(
            "| condition | paper | evolution | evolution-2 | members' mean | average |"
        ),
        "{table}"
    );
    // Training, the validation town, the paper's three conditions, under the header's two.
    assert_eq!(table.lines().count(), 7, "{table}");
    assert!(
        table.contains("| validation (Town01 copies) | - |"),
        "{table}"
    );
    // Each condition's weathers, one row each: 4 + 4 + 2 + 2 and the header's two.
    let weathers = ensemble
        .weathers_table
        .as_deref()
        .expect("a weathers table");
    assert!(
        weathers.starts_with("| condition | weather | evolution | evolution-2 | average |"),
        "{weathers}"
    );
    assert_eq!(weathers.lines().count(), 14, "{weathers}");
    assert_eq!(
        std::fs::read_to_string(dir.join("report/members.md")).unwrap(),
        format!("{table}\n{weathers}")
    );
    assert!(report.members_table.is_none());
    assert!(report.weathers_table.is_none());
    assert!(
        grown
            .iter()
            .any(|l| l.starts_with("average of 2 evolutions: the mean moved")),
        "{grown:?}"
    );
    assert_eq!(ensemble.evolutions.len(), 2);
    let read = |f: &str| -> Vec<f64> {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join(f)).unwrap()).unwrap();
        serde_json::from_value(v["parameters"].clone()).unwrap()
    };
    let (a, b, mean) = (
        read("evolution/best.json"),
        read("evolution-2/best.json"),
        read("ensemble.json"),
    );
    assert_ne!(a, b, "the second member drew nothing of its own");
    // Keeping the best member of the two by the validation town: the same members, a new
    // average (the one that drove the copies better), evaluated again.
    let best_one = tiny(&["ensemble.members=2", "ensemble.select=1"]);
    let mut kept = Vec::new();
    let one = run(&dir, &best_one, &mut kept);
    assert!(kept.contains(&"[evaluate] ...".to_string()), "{kept:?}");
    assert!(
        kept.contains(&"[validate-member-2] done already, skipped".to_string()),
        "{kept:?}"
    );
    let success = |f: &str| -> f64 {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join(f)).unwrap()).unwrap();
        let c = v["copies"].as_array().unwrap();
        c.iter()
            .map(|r| r["successes"].as_f64().unwrap())
            .sum::<f64>()
    };
    let (va, vb) = (
        success("evolution/validation.json"),
        success("evolution-2/validation.json"),
    );
    let average = read("ensemble.json");
    let (chosen, other) = if average == a { (va, vb) } else { (vb, va) };
    assert!(average == a || average == b, "{kept:?}");
    assert!(
        chosen >= other,
        "kept the member with {chosen} successes, not {other}"
    );
    assert_eq!(one.evolutions.len(), 1);
    let table = one.members_table.as_deref().unwrap();
    assert!(
        table.ends_with("members that drove the validation copies best\n"),
        "{table}"
    );
    assert_eq!(table.matches(" * |").count(), 1, "{table}");
    // Validating in other weathers too: each member is driven in the validation town again,
    // with the further copies, and the average chosen and evaluated again.
    let other_light = tiny(&[
        "ensemble.members=2",
        "ensemble.select=1",
        "ensemble.validation_other_weather_copies=1",
    ]);
    let mut again = Vec::new();
    run(&dir, &other_light, &mut again);
    for stage in ["validate-member-1", "validate-member-2", "evaluate"] {
        assert!(again.contains(&format!("[{stage}] ...")), "{again:?}");
    }
    assert!(
        again.contains(&"[evolve-2] done already, skipped".to_string()),
        "{again:?}"
    );
    let v: worker::validation::Validation = serde_json::from_str(
        &std::fs::read_to_string(dir.join("evolution-2/validation.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(v.copies.len(), 5);
    assert!(v.weathers_rate(false).is_some());
    let served = pipeline::serve_command(&dir, &other_light).unwrap();
    assert_eq!(
        served.matches(" --other-weather-copies 1 ").count(),
        2,
        "{served}"
    );
    let e = experiment::load_embedded(
        "tiny",
        &["ensemble.members=2".into(), "ensemble.select=3".into()],
    )
    .unwrap_err();
    assert!(
        format!("{e:#}").contains("ensemble.select keeps the best 3 of 2 members"),
        "{e:#}"
    );
    // The same members as services: one command per member with its run configuration,
    // then the average and its evaluation.
    let commands = pipeline::serve_command(&dir, &two).unwrap();
    let seed2 = worker::controller::member_seed(two.experiment.seed, 1);
    assert_eq!(
        commands.matches("coordinator serve --run-config").count(),
        2,
        "{commands}"
    );
    let served: coordinator::RunConfig =
        support::read_json(&dir.join("evolution-distributed-2/run-config.json")).unwrap();
    assert_eq!((served.episode_seed, served.cma.seed), (seed2, seed2));
    assert_eq!(
        served.objective,
        two.experiment.evolution.fitness.objective()
    );
    assert!(commands.contains("worker evaluate --bundle"), "{commands}");
    assert!(
        commands.contains("evolution-distributed-2/best.json"),
        "{commands}"
    );
    assert!(commands.contains("worker average --out"), "{commands}");
    // Keeping the best by validation: each member validated, then the average keeps one.
    let keeping = pipeline::serve_command(&dir, &best_one).unwrap();
    assert_eq!(
        keeping.matches("worker validate --bundle").count(),
        2,
        "{keeping}"
    );
    assert!(keeping.contains(" --keep-best 1 "), "{keeping}");
    // C on z alone: the services search 3 x latent + 3 numbers, under run ids of their own.
    let on_z = tiny(&["ensemble.members=2", "evolution.controller.inputs=z"]);
    pipeline::serve_command(&dir, &on_z).unwrap();
    let served: coordinator::RunConfig =
        support::read_json(&dir.join("evolution-distributed-2/run-config.json")).unwrap();
    assert_eq!(served.x0.len(), 3 * 16 + 3);
    assert!(served.run_id.ends_with("-z-m2"), "{}", served.run_id);
    for ((x, y), m) in a.iter().zip(&b).zip(&mean) {
        assert!((m - (x + y) / 2.0).abs() < 1e-12);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_pipeline_in_a_controller_subspace_evolves_there_and_hands_workers_full_controllers() {
    let dir = std::env::temp_dir().join(format!("pipeline-subspace-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let preset = tiny(&["evolution.controller.subspace=3"]);
    let mut said = Vec::new();
    run(&dir, &preset, &mut said);
    assert!(dir.join("subspace.done").exists());
    let found: worker::subspace::ControllerSubspace =
        support::read_json(&dir.join("subspace.json")).unwrap();
    let bundle = model::Bundle::load(&dir.join("bundle")).unwrap();
    let space = &found.subspace;
    assert_eq!(found.directions, 3);
    assert_eq!(space.search_dimension(), 3 * 3 + 3);
    assert_eq!(space.full_dimension(), bundle.controller_params());
    assert!(found.explained > 0.0 && found.explained < 1.0, "{found:?}");
    assert!(
        said.iter()
            .any(|l| l.starts_with("C searched in 12 numbers")),
        "{said:?}"
    );
    // The evolved controller is a full one that lies in the subspace, and it moved.
    let best: coordinator::BestFile = support::read_json(&dir.join("evolution/best.json")).unwrap();
    assert_eq!(best.parameters.len(), bundle.controller_params());
    let back = space.expand(&space.project(&best.parameters));
    for (a, b) in back.iter().zip(&best.parameters) {
        assert!((a - b).abs() < 1e-9, "best.json leaves the subspace");
    }
    assert!(best.parameters.iter().any(|v| *v != 0.0));
    assert_eq!(best.best_sample.len(), bundle.controller_params());
    // Every direction kept holds all of the variance; none is refused with a reason.
    let latents = model::dataset::Dataset::open(&dir.join("latents")).unwrap();
    let n = bundle.manifest.memory.latent + bundle.manifest.memory.hidden;
    let all = worker::subspace::controller_subspace(&bundle, &latents, n).unwrap();
    assert!((all.explained - 1.0).abs() < 1e-9, "{}", all.explained);
    assert!(found.explained < all.explained);
    let e = worker::subspace::controller_subspace(&bundle, &latents, 0)
        .unwrap_err()
        .to_string();
    assert!(e.contains(&format!("1 to {n} directions")), "{e}");
    // `worker mean-outputs`: C's raw outputs at each weather's mean input, W m + b, as a
    // hand computation from the means gives them. The run's latents are labelled with two
    // weathers, half their frames each, shard for shard.
    let data = two_weather_labels(&latents, &dir.join("two-weathers"));
    let means = worker::subspace::mean_inputs_by_weather(&bundle, &latents, &data).unwrap();
    assert_eq!(means.len(), 2, "{:?}", means.keys().collect::<Vec<_>>());
    let theta: Vec<f64> = (0..space.search_dimension())
        .map(|i| ((i * 7919) % 13) as f64 / 13.0 - 0.5)
        .collect();
    let x = space.expand(&theta);
    let c = model::Controller::from_flat(
        &x.iter().map(|&v| v as f32).collect::<Vec<_>>(),
        bundle.manifest.memory.latent,
        bundle.manifest.memory.hidden,
    )
    .unwrap();
    let reported = worker::subspace::mean_outputs_by_weather(&bundle, &c, &latents, &data).unwrap();
    assert_eq!(reported.len(), means.len());
    for (w, (mean, o)) in &reported {
        assert_eq!(mean, &means[w]);
        for r in 0..3 {
            let want = x[3 * n + r] + (0..n).map(|i| x[r * n + i] * mean.input[i]).sum::<f64>();
            assert!((f64::from(o[r]) - want).abs() < 1e-3, "{w} {o:?} {want}");
        }
    }
    // The services read the same file, under run ids of their own.
    pipeline::serve_command(&dir, &preset).unwrap();
    let served: coordinator::RunConfig =
        support::read_json(&dir.join("evolution-distributed/run-config.json")).unwrap();
    assert_eq!(served.subspace.as_ref(), Some(&found.subspace));
    assert_eq!(served.x0.len(), 3 * 3 + 3);
    assert!(served.run_id.ends_with("-s3"), "{}", served.run_id);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A data set of `weather` and `episode` labels for `latents`' frames, shard for shard: the
/// first half of the frames in ClearNoon, the rest in ClearSunset.
fn two_weather_labels(
    latents: &model::dataset::Dataset,
    out: &std::path::Path,
) -> model::dataset::Dataset {
    use model::dataset::{ArraySpec, DatasetWriter, KIND_FRAMES, Value};
    use model::npy::Dtype;
    let shard_rows = latents.manifest.shards[0].rows;
    let mut writer = DatasetWriter::create(
        out,
        KIND_FRAMES,
        vec![
            ArraySpec::new("episode", Dtype::U32, &[]),
            ArraySpec::new("weather", Dtype::U8, &[]),
        ],
        shard_rows,
        serde_json::json!({}),
    )
    .unwrap();
    let rows = latents.rows();
    let mut row = 0;
    for i in 0..latents.shards() {
        for id in latents.read_shard(i).unwrap().u32("episode").unwrap() {
            let weather = if row < rows / 2 { 1u8 } else { 8 };
            writer
                .push(&[Value::U32(&[id]), Value::U8(&[weather])])
                .unwrap();
            row += 1;
        }
    }
    writer.finish().unwrap();
    model::dataset::Dataset::open(out).unwrap()
}
