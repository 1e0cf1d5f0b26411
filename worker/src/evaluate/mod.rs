//! The paper's evaluation: a controller on the CoRL2017 benchmark, with the paper's numbers
//! side by side. Every figure in the tables is computed from the episodes as driven, here or by
//! the workers of a coordinator ([`distributed`]).

pub mod compare;
pub mod distributed;

use crate::driving::agent::Agent;
use crate::driving::rollout::{self, DriveOptions, Driven, EpisodePlan};
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use sim::benchmark::{self, BenchmarkEpisode, Condition, ConditionResult, Task};
use sim::geom::Vec2;
use sim::measure::CollisionKind;
use sim::{EpisodeSummary, Outcome, picture};
use std::fmt::Write as _;
use std::path::Path;

/// Success rates (%) on CARLA's CoRL2017 benchmark in the new town and new weathers, as
/// published (CARLA's simulator and towns, not ours; CoRL2017's rule: a collision does not end
/// an episode): Straight, One turn, Navigation, Navigation with dynamic obstacles.
pub const CARLA_PUBLISHED: [(&str, [f32; 4]); 7] = [
    ("MP (CARLA paper)", [50.0, 50.0, 47.0, 44.0]),
    ("IL / CIL (CARLA paper)", [80.0, 48.0, 44.0, 42.0]),
    ("RL / A3C (CARLA paper)", [68.0, 20.0, 6.0, 4.0]),
    ("CIRL (2018)", [98.0, 80.0, 68.0, 62.0]),
    ("CILRS (2019)", [96.0, 92.0, 92.0, 90.0]),
    ("LSD+ (2020)", [100.0, 100.0, 100.0, 98.0]),
    ("LBC (2019)", [100.0, 100.0, 100.0, 100.0]),
];

/// Success rates (%) on the Straight task from the paper's tables: modular pipeline (MP),
/// imitation learning (IL), reinforcement learning (RL), and the paper's approach.
pub const PAPER_STRAIGHT: [(Condition, [f32; 4]); 3] = [
    (Condition::NewTown, [92.0, 97.0, 74.0, 98.0]),
    (Condition::NewWeather, [100.0, 98.0, 86.0, 100.0]),
    (Condition::NewTownWeather, [50.0, 80.0, 68.0, 88.0]),
];

#[derive(Clone, Debug)]
pub struct EvaluationOptions {
    pub tasks: Vec<Task>,
    pub conditions: Vec<Condition>,
    /// Episodes driven in lockstep (one batched V call per step for all of them).
    pub batch: usize,
    /// Threads, each driving its own batch.
    pub threads: usize,
    /// A stress test rather than the benchmark: each episode's camera height and materials
    /// jittered by these amounts ([`sim::EnvConfig::camera_height_jitter`],
    /// [`sim::EnvConfig::material_jitter`]; both 0 in the benchmark).
    pub camera_height_jitter: f32,
    pub material_jitter: f32,
    /// The speed governor between C and the car ([`DriveOptions::governor_kmh`]): part of the
    /// agent, which a controller evolved with one must be evaluated with (None: the paper's C).
    pub governor_kmh: Option<f32>,
}

impl Default for EvaluationOptions {
    fn default() -> Self {
        EvaluationOptions {
            tasks: vec![Task::Straight],
            conditions: Condition::ALL.to_vec(),
            batch: 25,
            threads: 1,
            camera_height_jitter: 0.0,
            material_jitter: 0.0,
            governor_kmh: None,
        }
    }
}

/// One benchmark episode as driven.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub episode: BenchmarkEpisode,
    pub summary: EpisodeSummary,
    /// Where the car went, for the bird's-eye pictures (not written to JSON).
    #[serde(skip)]
    pub trajectory: Vec<Vec2>,
}

/// The approach of this project's agent: C evolved by CMA-ES on eq. 1's returns.
pub const OURS: &str = "ours";

fn ours() -> String {
    OURS.to_string()
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Evaluation {
    /// Which approach drove: [`OURS`] for an evolved C, or what the controller file names
    /// (`model imitate` writes "IL on z").
    #[serde(default = "ours")]
    pub approach: String,
    pub results: Vec<ConditionResult>,
    pub episodes: Vec<EpisodeRecord>,
    /// The speed governor the agent drove with ([`EvaluationOptions::governor_kmh`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub governor_kmh: Option<f32>,
}

/// Drives every episode of every task x condition with one agent, here.
pub fn evaluate(
    agent: &Agent,
    opts: &EvaluationOptions,
    progress: impl FnMut(usize, usize),
) -> Result<Evaluation> {
    let all = opts.episodes();
    let plans: Vec<EpisodePlan> = all.iter().map(EpisodePlan::benchmark).collect();
    let driven = drive_plans(
        agent,
        &plans,
        opts.batch,
        opts.threads,
        opts.drive_options(),
        progress,
    )?
    .into_iter()
    .map(|d| (d.summary, d.trajectory));
    Ok(Evaluation::driven_by(agent, opts, &all, driven))
}

/// Drives `plans` with one agent, in lockstep batches of `batch` episodes on `threads`
/// threads, and returns them as driven, in order. `progress` hears (done, all) after each
/// wave of batches.
pub(crate) fn drive_plans(
    agent: &Agent,
    plans: &[EpisodePlan],
    batch: usize,
    threads: usize,
    drive: DriveOptions,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<Driven>> {
    let chunks: Vec<&[EpisodePlan]> = plans.chunks(batch.max(1)).collect();
    let mut driven: Vec<Option<Vec<Driven>>> = vec![None; chunks.len()];
    let mut done = 0;
    for wave in (0..chunks.len()).collect::<Vec<_>>().chunks(threads.max(1)) {
        let outs: Vec<Result<Vec<Driven>>> = std::thread::scope(|s| {
            let handles: Vec<_> = wave
                .iter()
                .map(|&k| {
                    let chunk = chunks[k];
                    s.spawn(move || rollout::drive_agent(agent, chunk, drive, &[]))
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("evaluation thread panicked"))
                .collect()
        });
        for (&k, out) in wave.iter().zip(outs) {
            done += chunks[k].len();
            driven[k] = Some(out?);
        }
        progress(done, plans.len());
    }
    Ok(driven.into_iter().flatten().flatten().collect())
}

impl EvaluationOptions {
    /// How the episodes are driven: the benchmark's way, with the stress test's jitter if any.
    pub fn drive_options(&self) -> DriveOptions {
        DriveOptions {
            camera_height_jitter: self.camera_height_jitter,
            material_jitter: self.material_jitter,
            governor_kmh: self.governor_kmh,
            ..DriveOptions::benchmark()
        }
    }

    /// Whether any stress-test jitter is on (the tables are then not the benchmark's).
    pub fn stressed(&self) -> bool {
        self.camera_height_jitter != 0.0 || self.material_jitter != 0.0
    }

    /// Every episode to drive, task by task and condition by condition.
    pub fn episodes(&self) -> Vec<BenchmarkEpisode> {
        self.tasks
            .iter()
            .flat_map(|&t| {
                self.conditions
                    .iter()
                    .flat_map(move |&c| benchmark::episodes(t, c))
            })
            .collect()
    }
}

impl Evaluation {
    /// [`Evaluation::from_driven`], naming the approach where the agent says it (a controller's
    /// approach is its file's, which the caller names).
    pub(crate) fn driven_by(
        agent: &Agent,
        opts: &EvaluationOptions,
        all: &[BenchmarkEpisode],
        driven: impl IntoIterator<Item = (EpisodeSummary, Vec<Vec2>)>,
    ) -> Evaluation {
        let mut eval = Evaluation::from_driven(opts, all, driven);
        if let Some(approach) = agent.approach() {
            eval.approach = approach.to_string();
        }
        eval
    }

    /// The tables, from each episode of `all` as driven (its summary and path, in that order).
    pub fn from_driven(
        opts: &EvaluationOptions,
        all: &[BenchmarkEpisode],
        driven: impl IntoIterator<Item = (EpisodeSummary, Vec<Vec2>)>,
    ) -> Evaluation {
        let episodes: Vec<EpisodeRecord> = all
            .iter()
            .zip(driven)
            .map(|(e, (summary, trajectory))| EpisodeRecord {
                episode: *e,
                summary,
                trajectory,
            })
            .collect();
        let mut results = Vec::new();
        for &t in &opts.tasks {
            for &c in &opts.conditions {
                let eps: Vec<_> = episodes
                    .iter()
                    .filter(|r| r.episode.task == t && r.episode.condition == c)
                    .map(|r| (r.episode, r.summary.clone()))
                    .collect();
                results.push(ConditionResult::from_episodes(t, c, &eps));
            }
        }
        Evaluation {
            approach: ours(),
            results,
            episodes,
            governor_kmh: opts.governor_kmh,
        }
    }

    /// `task`'s success rate (0 to 1) in `condition`, if that pair was evaluated.
    pub fn success_rate(&self, task: Task, condition: Condition) -> Option<f32> {
        self.result(task, condition).map(|r| r.all.success_rate)
    }

    /// `task`'s results in `condition`, if that pair was evaluated.
    pub fn result(&self, task: Task, condition: Condition) -> Option<&ConditionResult> {
        self.results
            .iter()
            .find(|r| r.task == task && r.condition == condition)
    }

    /// The paper's table for the Straight task: its baselines and its result beside ours, with
    /// our rate's 95 % interval: the paper's numbers are one run of 50 to 100 episodes too, so a
    /// point or two either way of them is within what the benchmark can resolve.
    pub fn paper_table(&self) -> String {
        let a = &self.approach;
        let mut s = format!(
            "| condition | MP | IL | RL | paper | {a} | {a}, 95 % interval |\n|---|---|---|---|---|---|---|\n",
        );
        let ours = |c: Condition| {
            self.result(Task::Straight, c)
                .map_or("- | -".to_string(), |r| {
                    let [lo, hi] = r.all.success_interval_95;
                    format!(
                        "{:.0} ({}/{}) | {:.0}-{:.0}",
                        100.0 * r.all.success_rate,
                        r.all.successes,
                        r.all.episodes,
                        100.0 * lo,
                        100.0 * hi
                    )
                })
        };
        if self
            .results
            .iter()
            .any(|r| r.task == Task::Straight && r.condition == Condition::Training)
        {
            let _ = writeln!(
                s,
                "| training | - | - | - | - | {} |",
                ours(Condition::Training)
            );
        }
        for (c, [mp, il, rl, paper]) in PAPER_STRAIGHT {
            let _ = writeln!(
                s,
                "| {} | {mp:.0} | {il:.0} | {rl:.0} | {paper:.0} | {} |",
                c.name(),
                ours(c)
            );
        }
        s
    }

    /// Whether tasks beyond Straight were driven (the all-tasks table then says more than the
    /// paper's).
    pub fn beyond_straight(&self) -> bool {
        self.results.iter().any(|r| r.task != Task::Straight)
    }

    /// Every task evaluated in every condition, by CoRL2017's rule with the paper's in brackets
    /// (see [`sim::benchmark::Aggregate`]), then CARLA's published numbers in the new town and
    /// weathers: measured in CARLA, not here, so they stand beside ours, not against them.
    pub fn tasks_table(&self) -> String {
        let mut s = String::from(
            "Ours, in our simulator: success % by CoRL2017's rule (a collision does not end the episode), in brackets by the paper's (it does), with the CoRL2017 rate's 95 % interval.\n\n| task | training | new weather | new town | new town & weather |\n|---|---|---|---|---|\n",
        );
        for t in Task::ALL {
            if !self.results.iter().any(|r| r.task == t) {
                continue;
            }
            let _ = write!(s, "| {} |", t.name());
            for c in Condition::ALL {
                match self.result(t, c) {
                    Some(r) => {
                        let a = &r.all;
                        let [lo, hi] = a.corl2017_success_interval_95;
                        let _ = write!(
                            s,
                            " {:.0} ({:.0}), {:.0}-{:.0} |",
                            100.0 * a.corl2017_success_rate,
                            100.0 * a.success_rate,
                            100.0 * lo,
                            100.0 * hi
                        );
                    }
                    None => s += " - |",
                }
            }
            s += "\n";
        }
        s += "\nPublished, new town & weather, measured in CARLA (not our simulator), CoRL2017's rule:\n\n| method | straight | one turn | navigation | navigation dynamic |\n|---|---|---|---|---|\n";
        for (name, rates) in CARLA_PUBLISHED {
            let _ = writeln!(
                s,
                "| {name} | {:.0} | {:.0} | {:.0} | {:.0} |",
                rates[0], rates[1], rates[2], rates[3]
            );
        }
        let ours = |t: Task| {
            self.result(t, Condition::NewTownWeather)
                .map_or("-".to_string(), |r| {
                    format!("{:.0}", 100.0 * r.all.corl2017_success_rate)
                })
        };
        let _ = writeln!(
            s,
            "| {} (our simulator) | {} | {} | {} | {} |",
            self.approach,
            ours(Task::Straight),
            ours(Task::OneTurn),
            ours(Task::Navigation),
            ours(Task::NavigationDynamic)
        );
        s
    }

    /// Markdown: the paper's table, the all-tasks table when more than Straight was driven,
    /// then CARLA-style tables for every task and condition.
    pub fn markdown(&self) -> String {
        let mut s = String::from("## Success rate (%), Straight task\n\n");
        if let Some(g) = self.governor_kmh {
            let _ = writeln!(
                s,
                "C drove with a speed governor: its throttle cut at {g} km/h and above.\n"
            );
        }
        s += &self.paper_table();
        if self.beyond_straight() {
            s += "\n## Success rate (%), every task\n\n";
            s += &self.tasks_table();
        }
        s += "\n## Per task and condition\n\n";
        for r in &self.results {
            s += &r.table();
            s += "\n";
        }
        s += &self.failures_table();
        s
    }

    /// Markdown: every failed episode of every task and condition, by pose: how far it got,
    /// how it ended, and how near the goal it came, at which step and how far off the lane,
    /// so that a near miss (a car beside the goal) reads apart from a car that left the road.
    pub fn failures_table(&self) -> String {
        let mut s = String::from("## Failed episodes\n\n");
        for r in &self.results {
            let mut failed: Vec<&EpisodeRecord> = self
                .episodes
                .iter()
                .filter(|x| {
                    x.episode.task == r.task
                        && x.episode.condition == r.condition
                        && !x.summary.collision_free_success()
                })
                .collect();
            if failed.is_empty() {
                continue;
            }
            failed.sort_by_key(|x| (x.episode.pose, x.episode.weather.id()));
            let _ = writeln!(s, "{} / {}", r.task.name(), r.condition.name());
            let _ = writeln!(
                s,
                "| pose | weather | route m | driven m | steps | ended | nearest the goal, m | at step | off the lane there, m | return |"
            );
            let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
            for x in failed {
                let e = &x.summary;
                let _ = writeln!(
                    s,
                    "| {} | {} | {:.0} | {:.0} | {} | {} | {:.1} | {} | {:.2} | {:.0} |",
                    x.episode.pose,
                    x.episode.weather,
                    1000.0 * e.route_km,
                    1000.0 * e.km_driven,
                    e.steps,
                    ending(e.outcome),
                    e.closest_to_goal_m,
                    e.closest_to_goal_step,
                    e.lane_offset_at_closest_m,
                    e.return_,
                );
            }
            s += "\n";
        }
        if self
            .episodes
            .iter()
            .all(|x| x.summary.collision_free_success())
        {
            s += "None.\n";
        }
        s
    }

    /// Writes `results.json`, `results.md` and a bird's-eye PNG per task and condition (each
    /// episode's trajectory: green when it succeeded, red when not, on its route in blue).
    pub fn write(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        std::fs::write(
            dir.join("results.json"),
            serde_json::to_string_pretty(self)?,
        )
        .context("writing results.json")?;
        std::fs::write(dir.join("results.md"), self.markdown()).context("writing results.md")?;
        if self.beyond_straight() {
            for t in Task::ALL {
                let part = Evaluation {
                    approach: self.approach.clone(),
                    results: self
                        .results
                        .iter()
                        .filter(|r| r.task == t)
                        .cloned()
                        .collect(),
                    episodes: self
                        .episodes
                        .iter()
                        .filter(|x| x.episode.task == t)
                        .cloned()
                        .collect(),
                    governor_kmh: self.governor_kmh,
                };
                if !part.results.is_empty() {
                    let name = format!("results_{}.json", t.name());
                    support::write_json(&dir.join(&name), &part)?;
                }
            }
        }
        for r in &self.results {
            let town = sim::Town::get(r.condition.town());
            let mut map = picture::BirdsEye::new(&town, 0.6);
            for x in self
                .episodes
                .iter()
                .filter(|x| x.episode.task == r.task && x.episode.condition == r.condition)
            {
                if let Ok(route) = town.plan(x.episode.spec.start, x.episode.spec.goal) {
                    map.polyline(&route.path.points, [70, 110, 230], 3);
                }
                map.polyline(
                    &x.trajectory,
                    if x.summary.collision_free_success() {
                        [40, 220, 60]
                    } else {
                        [240, 50, 40]
                    },
                    1,
                );
            }
            map.save(&dir.join(format!(
                "birdseye_{}_{}.png",
                r.task.name(),
                r.condition.name()
            )))?;
        }
        Ok(())
    }
}

/// How an episode ended, in a word or two.
pub(crate) fn ending(outcome: Option<Outcome>) -> &'static str {
    match outcome {
        Some(Outcome::Success) => "goal",
        Some(Outcome::Collision(CollisionKind::Other)) => "hit the static world",
        Some(Outcome::Collision(CollisionKind::Vehicle)) => "hit a vehicle",
        Some(Outcome::Collision(CollisionKind::Pedestrian)) => "hit a pedestrian",
        Some(Outcome::TimeOut) => "timed out",
        None => "step limit",
    }
}

/// Writes a GIF of the camera for the first episode of each task and condition, driving it
/// again with its frames recorded (episodes are deterministic, so it is the one evaluated, as
/// long as `drive` is the evaluation's: [`EvaluationOptions::drive_options`]).
pub fn write_gifs(agent: &Agent, eval: &Evaluation, drive: DriveOptions, dir: &Path) -> Result<()> {
    for r in &eval.results {
        let Some(first) = benchmark::episodes(r.task, r.condition).into_iter().next() else {
            continue;
        };
        let driven = rollout::drive_agent(agent, &[EpisodePlan::benchmark(&first)], drive, &[0])?;
        let name = format!("episode_{}_{}.gif", r.task.name(), r.condition.name());
        picture::save_gif(&driven[0].frames, 5, 2, &dir.join(name))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every episode of Straight in the new weathers, where pose 7 fails in both weathers
    /// (a collision 2.5 m beside its goal) and the rest succeed.
    fn evaluation_failing_pose_7() -> Evaluation {
        let episodes: Vec<EpisodeRecord> =
            benchmark::episodes(Task::Straight, Condition::NewWeather)
                .into_iter()
                .map(|b| {
                    let failed = b.pose == 7;
                    let summary = EpisodeSummary {
                        spec: b.spec,
                        outcome: Some(if failed {
                            Outcome::Collision(CollisionKind::Other)
                        } else {
                            Outcome::Success
                        }),
                        success: !failed,
                        steps: if failed { 141 } else { 100 },
                        time_s: 10.0,
                        return_: if failed { -37.0 } else { 80.0 },
                        route_km: 0.08,
                        final_distance_km: if failed { 0.4 } else { 0.0 },
                        km_driven: if failed { 0.09 } else { 0.08 },
                        offroad_infractions: 0,
                        otherlane_infractions: 0,
                        collisions_vehicles: 0,
                        collisions_pedestrians: 0,
                        collisions_other: failed as usize,
                        mean_lane_offset_m: 0.3,
                        max_lane_offset_m: if failed { 6.0 } else { 0.5 },
                        closest_to_goal_m: if failed { 2.5 } else { 0.4 },
                        closest_to_goal_step: if failed { 96 } else { 100 },
                        lane_offset_at_closest_m: if failed { 2.25 } else { 0.1 },
                    };
                    EpisodeRecord {
                        episode: b,
                        summary,
                        trajectory: Vec::new(),
                    }
                })
                .collect();
        let pairs: Vec<_> = episodes
            .iter()
            .map(|x| (x.episode, x.summary.clone()))
            .collect();
        Evaluation {
            approach: ours(),
            results: vec![ConditionResult::from_episodes(
                Task::Straight,
                Condition::NewWeather,
                &pairs,
            )],
            episodes,
            governor_kmh: None,
        }
    }

    #[test]
    fn failures_table_lists_each_failed_episode_and_no_success() {
        let eval = evaluation_failing_pose_7();
        let table = eval.failures_table();
        let rows: Vec<&str> = table.lines().filter(|l| l.starts_with("| 7 |")).collect();
        assert_eq!(
            rows,
            [
                "| 7 | WetCloudyNoon (4) | 80 | 90 | 141 | hit the static world | 2.5 | 96 | 2.25 | -37 |",
                "| 7 | SoftRainSunset (14) | 80 | 90 | 141 | hit the static world | 2.5 | 96 | 2.25 | -37 |",
            ],
            "{table}"
        );
        let data_rows = table
            .lines()
            .filter(|l| l.starts_with("| ") && !l.starts_with("| pose"))
            .count();
        assert_eq!(data_rows, 2, "{table}");
        assert!(eval.markdown().ends_with(&table));
    }

    #[test]
    fn a_governed_evaluation_says_so_in_its_report_and_its_json() {
        let plain = evaluation_failing_pose_7();
        assert!(!plain.markdown().contains("governor"));
        let json = serde_json::to_value(&plain).unwrap();
        assert!(json.get("governor_kmh").is_none());
        let governed = Evaluation {
            approach: ours(),
            governor_kmh: Some(30.0),
            ..plain
        };
        assert!(
            governed
                .markdown()
                .contains("C drove with a speed governor: its throttle cut at 30 km/h")
        );
        let back: Evaluation =
            serde_json::from_value(serde_json::to_value(&governed).unwrap()).unwrap();
        assert_eq!(back.governor_kmh, Some(30.0));
        let opts = EvaluationOptions {
            governor_kmh: Some(30.0),
            ..EvaluationOptions::default()
        };
        assert_eq!(opts.drive_options().governor_kmh, Some(30.0));
        assert!(!opts.stressed());
    }

    #[test]
    fn failures_table_is_empty_without_failures() {
        let mut eval = evaluation_failing_pose_7();
        eval.episodes.retain(|x| x.summary.success);
        assert_eq!(eval.failures_table(), "## Failed episodes\n\nNone.\n");
    }

    #[test]
    fn paper_table_puts_our_rate_and_its_interval_beside_the_papers() {
        let table = evaluation_failing_pose_7().paper_table();
        // 48 of 50: Wilson's 95 % interval is 86.5-98.9 %, which holds the paper's 100.
        assert!(
            table.contains("| new-weather | 100 | 98 | 86 | 100 | 96 (48/50) | 87-99 |"),
            "{table}"
        );
        // Conditions not driven read as such, not as 0 %.
        assert!(
            table.contains("| new-town | 92 | 97 | 74 | 98 | - | - |"),
            "{table}"
        );
        assert!(!table.contains("| training |"), "{table}");
        assert!(
            table.contains("| paper | ours | ours, 95 % interval |"),
            "{table}"
        );
    }

    #[test]
    fn a_baseline_is_named_in_its_tables_and_its_json() {
        let mut eval = evaluation_failing_pose_7();
        eval.approach = "IL on z".into();
        assert!(
            eval.paper_table()
                .contains("| paper | IL on z | IL on z, 95 % interval |"),
            "{}",
            eval.paper_table()
        );
        let json = serde_json::to_value(&eval).unwrap();
        assert_eq!(json["approach"], "IL on z");
        // Files written before the field read as this project's agent.
        let mut old = json;
        old.as_object_mut().unwrap().remove("approach");
        let read: Evaluation = serde_json::from_value(old).unwrap();
        assert_eq!(read.approach, OURS);
    }
}
