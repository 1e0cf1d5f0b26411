//! A validation town: Town01's restyled copies, driven in the training weathers, to say how a
//! controller drives roads it never trained on without looking at Town02.
//!
//! # Why copies of Town01
//!
//! The benchmark's new town is the test set: choosing among evolutions by their Town02 score
//! would report a number the choice was fitted to. Yet returns in Town01 do not tell a
//! controller that keeps any lane from one that keeps Town01's: on the paper-size bundle the
//! member with the best training return failed Town02 in every weather. A restyled copy
//! ([`sim::town::TownStyle::restyled`]) has Town01's roads with other lane, pavement and kerb
//! widths, markings and buildings, which is how Town02 differs from Town01 too. The copies
//! used here are numbered above [`MAX_VARIANTS`], and neither the training data nor the
//! evolution drives in any copy, so they stay unseen.
//!
//! # Other light
//!
//! Copies in the training weathers say nothing of the benchmark's new weathers. Further copies
//! can each drive under one of the [`other_weathers`]: presets that neither the training
//! data, the evolution nor the benchmark use, so the benchmark's two test weathers stay
//! unseen. With both kinds, a controller's [`Validation::score`] weighs the two alike, as the
//! benchmark's new town and new town & weather are two columns of one table.

use crate::driving::agent::Agent;
use crate::driving::rollout::DriveOptions;
use crate::driving::rollout::EpisodePlan;
use crate::evaluate::drive_plans;
use anyhow::{Result, ensure};
use serde::{Deserialize, Serialize};
use sim::Weather;
use sim::benchmark::{self, Condition, Task};
use sim::town::{MAX_VARIANTS, Town, TownId};
use std::fmt::Write as _;

/// The first copy of Town01 that validation drives in.
pub const FIRST_COPY: u32 = MAX_VARIANTS + 1;

/// The weather presets that no stage trains in and the benchmark does not test in, by id
/// (`Default` left out: it is ClearNoon's light).
pub fn other_weathers() -> Vec<Weather> {
    Weather::all()
        .filter(|w| w.id() != 0 && !Weather::TRAIN.contains(w) && !Weather::TEST.contains(w))
        .collect()
}

#[derive(Clone, Debug)]
pub struct ValidationOptions {
    pub task: Task,
    /// Copies of Town01 driven, [`FIRST_COPY`] onwards; copy `j` in the `j`-th training
    /// weather (round robin), each on the task's 25 poses.
    pub copies: u32,
    /// Further copies, after those: copy `j` of them in the `j`-th of [`other_weathers`]
    /// (round robin), on the poses of the `j`-th training weather's copy.
    pub other_weather_copies: u32,
    /// Episodes driven in lockstep.
    pub batch: usize,
    /// Threads, each driving its own batch.
    pub threads: usize,
    /// The speed governor the agent drives with ([`DriveOptions::governor_kmh`]).
    pub governor_kmh: Option<f32>,
}

impl Default for ValidationOptions {
    fn default() -> Self {
        ValidationOptions {
            task: Task::Straight,
            copies: 4,
            other_weather_copies: 0,
            batch: 25,
            threads: 1,
            governor_kmh: None,
        }
    }
}

/// How a controller drove one copy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CopyResult {
    pub copy: u32,
    pub weather: Weather,
    pub successes: usize,
    pub episodes: usize,
    /// The mean distance of the car from its route's centreline, metres, over the episodes.
    pub mean_lane_offset_m: f32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Validation {
    pub task: Task,
    pub copies: Vec<CopyResult>,
}

/// The episodes of `opts`: the training condition's episodes (their poses and seeds) moved
/// into the copies, the copy's spawn points standing where Town01's do.
pub fn plans(opts: &ValidationOptions) -> Result<Vec<crate::EpisodePlan>> {
    ensure!(opts.copies >= 1, "validation needs at least one copy");
    let training = benchmark::episodes(opts.task, Condition::Training);
    let weathers = Condition::Training.weathers();
    let others = other_weathers();
    let town = Town::get(TownId::Town01);
    // (copy, the training weather whose episodes it drives, the weather it drives them in)
    let trained = (0..opts.copies).map(|j| {
        let w = weathers[j as usize % weathers.len()];
        (FIRST_COPY + j, w, w)
    });
    let other = (0..opts.other_weather_copies).map(|j| {
        let poses = weathers[j as usize % weathers.len()];
        (
            FIRST_COPY + opts.copies + j,
            poses,
            others[j as usize % others.len()],
        )
    });
    let mut out = Vec::new();
    for (k, poses, weather) in trained.chain(other) {
        let copy = Town::variant(TownId::Town01, k);
        for e in training.iter().filter(|e| e.weather == poses) {
            let (start, goal) = (e.spec.start, e.spec.goal);
            let (Some(s), Some(g)) = (
                town.spawn_in_copy(&copy, start),
                town.spawn_in_copy(&copy, goal),
            ) else {
                anyhow::bail!(
                    "pose {} ({start} -> {goal}) of {} has no place in copy {k} of Town01",
                    e.pose,
                    opts.task.name()
                );
            };
            let mut p = EpisodePlan::benchmark(e);
            p.spec.start = s;
            p.spec.goal = g;
            p.town_variant = k;
            p.weather = weather;
            out.push(p);
        }
    }
    Ok(out)
}

/// Drives `agent` on every validation episode, here.
pub fn validate(agent: &Agent, opts: &ValidationOptions) -> Result<Validation> {
    let plans = plans(opts)?;
    let driven = drive_plans(
        agent,
        &plans,
        opts.batch,
        opts.threads,
        DriveOptions {
            governor_kmh: opts.governor_kmh,
            // The paper's rule, which the members are chosen by.
            end_on_collision: true,
            ..DriveOptions::benchmark()
        },
        |_, _| {},
    )?;
    let mut copies: Vec<CopyResult> = Vec::new();
    for d in &driven {
        let (copy, weather) = (d.plan.town_variant, d.plan.weather);
        let i = match copies.iter().position(|c| c.copy == copy) {
            Some(i) => i,
            None => {
                copies.push(CopyResult {
                    copy,
                    weather,
                    successes: 0,
                    episodes: 0,
                    mean_lane_offset_m: 0.0,
                });
                copies.len() - 1
            }
        };
        let c = &mut copies[i];
        c.successes += usize::from(d.summary.success);
        c.episodes += 1;
        c.mean_lane_offset_m += d.summary.mean_lane_offset_m;
    }
    for c in &mut copies {
        c.mean_lane_offset_m /= c.episodes as f32;
    }
    Ok(Validation {
        task: opts.task,
        copies,
    })
}

impl Validation {
    /// The share of validation episodes that reached their goal (0 to 1).
    pub fn success_rate(&self) -> f32 {
        rate(self.copies.iter())
    }

    /// The share of successes in the copies driven in the training weathers (`true`) or in
    /// [`other_weathers`] (`false`); None where no copy was.
    pub fn weathers_rate(&self, training: bool) -> Option<f32> {
        let mut group = self
            .copies
            .iter()
            .filter(|c| Weather::TRAIN.contains(&c.weather) == training)
            .peekable();
        group.peek()?;
        Some(rate(group))
    }

    /// What the members are ranked by: the mean of the training weathers' and the other
    /// weathers' success rates, or the one of them that was driven.
    pub fn score(&self) -> f32 {
        match (self.weathers_rate(true), self.weathers_rate(false)) {
            (Some(a), Some(b)) => (a + b) / 2.0,
            (Some(r), None) | (None, Some(r)) => r,
            (None, None) => 0.0,
        }
    }

    /// The mean distance of the car from its route's centreline over every episode, metres.
    pub fn mean_lane_offset_m(&self) -> f32 {
        let (sum, n) = self.copies.iter().fold((0.0, 0), |(s, n), c| {
            (s + c.mean_lane_offset_m * c.episodes as f32, n + c.episodes)
        });
        if n == 0 { 0.0 } else { sum / n as f32 }
    }

    /// A validation of one copy with this many successes of 25, at this mean lane offset.
    #[cfg(test)]
    pub(crate) fn of_25(successes: usize, mean_lane_offset_m: f32) -> Validation {
        Validation {
            task: Task::Straight,
            copies: vec![CopyResult {
                copy: FIRST_COPY,
                weather: Weather::CLEAR_NOON,
                successes,
                episodes: 25,
                mean_lane_offset_m,
            }],
        }
    }

    /// One row per copy and the total, as Markdown.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "{} in Town01's restyled copies (validation)\n\n| copy | weather | success | mean lane offset (m) |\n|---|---|---|---|\n",
            self.task.name()
        );
        for c in &self.copies {
            let _ = writeln!(
                s,
                "| {} | {} | {}/{} | {:.2} |",
                c.copy, c.weather, c.successes, c.episodes, c.mean_lane_offset_m
            );
        }
        let _ = writeln!(s, "| all | - | {:.0} % | - |", 100.0 * self.success_rate());
        if let (Some(a), Some(b)) = (self.weathers_rate(true), self.weathers_rate(false)) {
            let _ = writeln!(
                s,
                "\ntraining weathers {:.0} %, other weathers {:.0} %: score {:.1} %",
                100.0 * a,
                100.0 * b,
                100.0 * self.score()
            );
        }
        s
    }
}

fn rate<'a>(copies: impl Iterator<Item = &'a CopyResult>) -> f32 {
    let (s, n) = copies.fold((0, 0), |(s, n), c| (s + c.successes, n + c.episodes));
    if n == 0 { 0.0 } else { s as f32 / n as f32 }
}

/// The members an ensemble averages, by index in ascending order: all of them, or the `n` that
/// drove the validation copies best: the highest [`Validation::score`], then the smaller mean
/// lane offset, then the earlier member, so that the choice never looks at the benchmark.
pub fn keep_best(validations: &[Validation], n: Option<usize>) -> Vec<usize> {
    let mut order: Vec<usize> = (0..validations.len()).collect();
    if let Some(n) = n {
        order.sort_by(|&a, &b| {
            let (va, vb) = (&validations[a], &validations[b]);
            vb.score()
                .total_cmp(&va.score())
                .then(va.mean_lane_offset_m().total_cmp(&vb.mean_lane_offset_m()))
                .then(a.cmp(&b))
        });
        order.truncate(n);
        order.sort_unstable();
    }
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_drives_the_training_poses_in_copies_no_training_run_can_drive_in() {
        let opts = ValidationOptions {
            copies: 5,
            ..ValidationOptions::default()
        };
        let all = plans(&opts).unwrap();
        let poses = benchmark::poses(TownId::Town01, Task::Straight).len();
        assert_eq!(all.len(), 5 * poses);
        let weathers = Condition::Training.weathers();
        for (j, copy) in all.chunks(poses).enumerate() {
            let k = FIRST_COPY + j as u32;
            assert!(k > MAX_VARIANTS);
            let town = Town::variant(TownId::Town01, k);
            for p in copy {
                assert_eq!((p.town, p.town_variant), (TownId::Town01, k));
                assert_eq!(p.weather, weathers[j % weathers.len()]);
                assert!(p.spec.start < town.spawn_points().len());
                assert!(p.spec.goal < town.spawn_points().len());
                assert_ne!(p.spec.start, p.spec.goal);
            }
        }
        // The copies differ from Town01 and from each other.
        let style = |k| Town::variant(TownId::Town01, k).style.lane_width;
        assert_ne!(style(FIRST_COPY), style(0));
        assert_ne!(style(FIRST_COPY), style(FIRST_COPY + 1));
        assert!(plans(&ValidationOptions { copies: 0, ..opts }).is_err());
    }

    #[test]
    fn success_rate_counts_every_copy_s_episodes() {
        let c = |copy, successes, episodes| CopyResult {
            copy,
            weather: Weather::CLEAR_NOON,
            successes,
            episodes,
            mean_lane_offset_m: 0.3,
        };
        let v = Validation {
            task: Task::Straight,
            copies: vec![c(33, 25, 25), c(34, 5, 25)],
        };
        assert_eq!(v.success_rate(), 0.6);
        assert!(
            v.markdown()
                .contains("| 34 | ClearNoon (1) | 5/25 | 0.30 |")
        );
        assert!(v.markdown().contains("| all | - | 60 % | - |"));
    }

    #[test]
    fn other_weather_copies_drive_the_weathers_no_stage_and_no_test_uses() {
        let others = other_weathers();
        assert_eq!(others.len(), 8);
        for w in &others {
            assert!(w.id() != 0 && !Weather::TRAIN.contains(w) && !Weather::TEST.contains(w));
        }
        let opts = ValidationOptions {
            copies: 4,
            other_weather_copies: 9,
            ..ValidationOptions::default()
        };
        let all = plans(&opts).unwrap();
        let poses = benchmark::poses(TownId::Town01, Task::Straight).len();
        assert_eq!(all.len(), 13 * poses);
        let trained = plans(&ValidationOptions {
            other_weather_copies: 0,
            ..opts.clone()
        })
        .unwrap();
        // The copies in the training weathers are driven as without the others.
        assert_eq!(all[..4 * poses], trained[..]);
        for (j, copy) in all[4 * poses..].chunks(poses).enumerate() {
            let k = FIRST_COPY + 4 + j as u32;
            // Round robin over the other weathers, each copy on a training weather's poses
            // and seeds, in a copy of its own.
            let same_poses = &trained[(j % 4) * poses..(j % 4 + 1) * poses];
            for (p, q) in copy.iter().zip(same_poses) {
                assert_eq!((p.town_variant, p.weather), (k, others[j % others.len()]));
                assert_eq!(p.seed, q.seed);
            }
        }
    }

    #[test]
    fn the_score_weighs_training_and_other_weathers_alike() {
        let c = |copy, weather, successes| CopyResult {
            copy,
            weather,
            successes,
            episodes: 25,
            mean_lane_offset_m: 0.3,
        };
        let other = other_weathers()[0];
        // One copy in a training weather and two in another weather, with these successes.
        let drove = |trained, other_1, other_2| Validation {
            task: Task::Straight,
            copies: vec![
                c(33, Weather::CLEAR_NOON, trained),
                c(34, other, other_1),
                c(35, other, other_2),
            ],
        };
        // a: 25 of 25 in the training weather, 24 of 50 in the others: 65 % pooled, score 74 %.
        let a = drove(25, 12, 12);
        // b: 15 of 25 and 40 of 50: 73 % pooled, score 70 %.
        let b = drove(15, 20, 20);
        assert!(b.success_rate() > a.success_rate());
        assert_eq!(a.weathers_rate(true), Some(1.0));
        assert_eq!(a.weathers_rate(false), Some(0.48));
        assert!((a.score() - 0.74).abs() < 1e-6);
        assert!((b.score() - 0.70).abs() < 1e-6);
        assert_eq!(keep_best(&[b.clone(), a.clone()], Some(1)), [1]);
        assert!(a.markdown().contains("score 74.0 %"));
        // Without other weathers the score is the success rate.
        let plain = Validation::of_25(20, 0.2);
        assert_eq!(plain.weathers_rate(false), None);
        assert_eq!(plain.score(), plain.success_rate());
    }

    fn validated(successes: usize, offset: f32) -> Validation {
        Validation::of_25(successes, offset)
    }

    #[test]
    fn the_average_keeps_the_members_that_drove_the_validation_copies_best() {
        let v = [
            validated(20, 0.4),
            validated(5, 0.1),
            validated(24, 0.6),
            validated(20, 0.3),
        ];
        assert_eq!(keep_best(&v, None), [0, 1, 2, 3]);
        // The most successes first, then the smaller lane offset; in member order.
        assert_eq!(keep_best(&v, Some(1)), [2]);
        assert_eq!(keep_best(&v, Some(2)), [2, 3]);
        assert_eq!(keep_best(&v, Some(3)), [0, 2, 3]);
        assert_eq!(keep_best(&v, Some(4)), [0, 1, 2, 3]);
        // A tie in both goes to the earlier member.
        assert_eq!(
            keep_best(&[validated(9, 0.2), validated(9, 0.2)], Some(1)),
            [0]
        );
    }
}
