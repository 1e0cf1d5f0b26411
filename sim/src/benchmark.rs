//! The CoRL2017 benchmark: tasks x conditions, their fixed start/goal poses, and the results
//! table in the terms of CARLA's results printer.
//!
//! Each town has 25 start/goal pairs per task, chosen once by a fixed procedure from its spawn
//! points: Straight (no turn on the route), One turn (exactly one), Navigation (two or more, a
//! longer route); Navigation with dynamic obstacles reuses the Navigation pairs with traffic.
//! A condition picks the town and weathers; every pair is driven once in every weather.

use crate::env::{EpisodeSpec, EpisodeSummary};
use crate::error::SimError;
use crate::town::{Route, Town, TownId};
use crate::traffic::TrafficConfig;
use crate::weather::Weather;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::str::FromStr;
use std::sync::OnceLock;

pub const POSES_PER_TASK: usize = 25;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Task {
    Straight,
    OneTurn,
    Navigation,
    NavigationDynamic,
}

impl Task {
    pub const ALL: [Task; 4] = [
        Task::Straight,
        Task::OneTurn,
        Task::Navigation,
        Task::NavigationDynamic,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Task::Straight => "straight",
            Task::OneTurn => "one-turn",
            Task::Navigation => "navigation",
            Task::NavigationDynamic => "navigation-dynamic",
        }
    }
    /// CoRL2017's traffic: 20 cars and 50 pedestrians in Town01, 15 and 50 in Town02.
    pub fn traffic(self, town: TownId) -> TrafficConfig {
        match (self, town) {
            (Task::NavigationDynamic, TownId::Town01) => TrafficConfig {
                vehicles: 20,
                pedestrians: 50,
            },
            (Task::NavigationDynamic, TownId::Town02) => TrafficConfig {
                vehicles: 15,
                pedestrians: 50,
            },
            _ => TrafficConfig::default(),
        }
    }
    /// Which kind of route the task drives: 0 Straight, 1 One turn, 2 Navigation (with or
    /// without traffic, on the same routes).
    fn routes(self) -> usize {
        match self {
            Task::Straight => 0,
            Task::OneTurn => 1,
            Task::Navigation | Task::NavigationDynamic => 2,
        }
    }

    fn accepts(self, turns: usize, length_m: f32) -> bool {
        self.accepts_turns(turns) && self.accepts_length(length_m)
    }

    fn accepts_turns(self, turns: usize) -> bool {
        match self {
            Task::Straight => turns == 0,
            Task::OneTurn => turns == 1,
            Task::Navigation | Task::NavigationDynamic => turns >= 2,
        }
    }

    fn accepts_length(self, length_m: f32) -> bool {
        match self {
            Task::Straight => (45.0..=260.0).contains(&length_m),
            Task::OneTurn => (50.0..=300.0).contains(&length_m),
            Task::Navigation | Task::NavigationDynamic => (150.0..=700.0).contains(&length_m),
        }
    }
}

impl FromStr for Task {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Task, SimError> {
        Task::ALL
            .into_iter()
            .find(|t| t.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| SimError::UnknownName {
                kind: "task",
                value: s.to_string(),
                expected: "straight, one-turn, navigation, navigation-dynamic",
            })
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Condition {
    Training,
    NewWeather,
    NewTown,
    NewTownWeather,
}

impl Condition {
    pub const ALL: [Condition; 4] = [
        Condition::Training,
        Condition::NewWeather,
        Condition::NewTown,
        Condition::NewTownWeather,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Condition::Training => "training",
            Condition::NewWeather => "new-weather",
            Condition::NewTown => "new-town",
            Condition::NewTownWeather => "new-town-weather",
        }
    }
    pub fn town(self) -> TownId {
        match self {
            Condition::Training | Condition::NewWeather => TownId::Town01,
            Condition::NewTown | Condition::NewTownWeather => TownId::Town02,
        }
    }
    pub fn weathers(self) -> &'static [Weather] {
        match self {
            Condition::Training | Condition::NewTown => &Weather::TRAIN,
            Condition::NewWeather | Condition::NewTownWeather => &Weather::TEST,
        }
    }
}

impl FromStr for Condition {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Condition, SimError> {
        Condition::ALL
            .into_iter()
            .find(|c| c.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| SimError::UnknownName {
                kind: "condition",
                value: s.to_string(),
                expected: "training, new-weather, new-town, new-town-weather",
            })
    }
}

/// (start, goal) spawn-point pairs.
type Pairs = Vec<(usize, usize)>;
/// A town's pairs for Straight, One turn and Navigation, in that order ([`Task::routes`]).
type TownPoses = [Pairs; 3];

/// The 25 (start, goal) spawn-point pairs of each task in a town.
pub fn poses(town: TownId, task: Task) -> &'static [(usize, usize)] {
    static CACHE: [OnceLock<TownPoses>; 2] = [OnceLock::new(), OnceLock::new()];
    &CACHE[town as usize].get_or_init(|| choose_poses(&Town::get(town)))[task.routes()]
}

/// Every (start, goal) spawn-point pair of a town whose route fits the task, in order of start
/// then goal: the 25 poses of [`poses`] and all the others like them. Straight has 683 in
/// Town01, from 146 of its 190 spawn points. A fitness that draws its routes from here trains
/// on the whole town's roads instead of the 25 routes the benchmark's training condition tests.
pub fn route_pool(town: TownId, task: Task) -> &'static [(usize, usize)] {
    static CACHE: [OnceLock<Pairs>; 6] = [const { OnceLock::new() }; 6];
    CACHE[3 * town as usize + task.routes()].get_or_init(|| {
        pairs_where(&Town::get(town), task, |route| {
            task.accepts_turns(route.turns)
        })
    })
}

/// The spawn-point pairs, in order of start then goal, whose route has the task's length
/// (checked first, as it needs no route) and whose planned route then passes `keep`.
fn pairs_where(town: &Town, lengths_of: Task, keep: impl Fn(&Route) -> bool) -> Pairs {
    let n = town.spawn_points().len();
    let mut pool = Vec::new();
    for a in 0..n {
        let search = town.search(a);
        for b in (0..n).filter(|&b| b != a) {
            let len = town.route_length(&search, a, b);
            if !lengths_of.accepts_length(len) {
                continue;
            }
            if let Ok(route) = town.plan(a, b)
                && keep(&route)
            {
                pool.push((a, b));
            }
        }
    }
    pool
}

/// Walks all spawn-point pairs in a fixed shuffled order and keeps the first 25 that fit each
/// task, each start used once per task so that the poses spread over the town.
fn choose_poses(town: &Town) -> TownPoses {
    let n = town.spawn_points().len();
    let mut pairs: Vec<(usize, usize)> = (0..n)
        .flat_map(|a| (0..n).filter(move |&b| b != a).map(move |b| (a, b)))
        .collect();
    pairs.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(
        0xc0_2017 + town.id as u64,
    ));
    let tasks = [Task::Straight, Task::OneTurn, Task::Navigation];
    let mut out: TownPoses = Default::default();
    let mut used = vec![[false; 3]; n];
    let mut searches: Vec<Option<crate::town::route::Search>> = (0..n).map(|_| None).collect();
    for (a, b) in pairs {
        if out.iter().all(|v| v.len() == POSES_PER_TASK) {
            break;
        }
        let search = searches[a].get_or_insert_with(|| town.search(a));
        let len = town.route_length(search, a, b);
        if !(45.0..=700.0).contains(&len) {
            continue;
        }
        let Ok(route) = town.plan(a, b) else { continue };
        for (k, task) in tasks.iter().enumerate() {
            if out[k].len() < POSES_PER_TASK && !used[a][k] && task.accepts(route.turns, len) {
                out[k].push((a, b));
                used[a][k] = true;
            }
        }
    }
    for (k, task) in tasks.iter().enumerate() {
        assert_eq!(
            out[k].len(),
            POSES_PER_TASK,
            "{}: only {} poses for {}",
            town.id,
            out[k].len(),
            task.name()
        );
    }
    out
}

/// One benchmark episode: which task, condition, weather and pose.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct BenchmarkEpisode {
    pub task: Task,
    pub condition: Condition,
    pub weather: Weather,
    pub pose: usize,
    pub spec: EpisodeSpec,
    /// Seed of the episode (traffic, rain): fixed per episode, so benchmark runs repeat exactly.
    pub seed: u64,
}

/// Every episode of a task under a condition: 25 poses x the condition's weathers.
pub fn episodes(task: Task, condition: Condition) -> Vec<BenchmarkEpisode> {
    let town = condition.town();
    let mut out = Vec::new();
    for &weather in condition.weathers() {
        for (pose, &(start, goal)) in poses(town, task).iter().enumerate() {
            out.push(BenchmarkEpisode {
                task,
                condition,
                weather,
                pose,
                spec: EpisodeSpec {
                    start,
                    goal,
                    traffic: task.traffic(town),
                },
                seed: 1000 * weather.id() as u64 + pose as u64,
            });
        }
    }
    out
}

/// A failed episode whose car came this near the goal reached it and missed: it passed the
/// goal beside the lane's centre, or crashed at it. The success radius is 2 m, half a lane, so
/// a car that drives a route through but keeps to the lane's edge fails as surely as one that
/// leaves the road halfway; the tables count the two apart.
pub const NEAR_MISS_M: f32 = 5.0;

/// The standard normal quantile of a two-sided 95 % interval.
pub const Z_95: f64 = 1.959_963_984_540_054;

/// Wilson's score interval for `successes` of `trials` at normal quantile `z`: unlike the
/// textbook `p +- z sqrt(p (1 - p) / n)`, it stays inside [0, 1] and does not collapse to a
/// point at 0 or `n` successes, which is where a benchmark's rates live.
pub fn wilson_interval(successes: usize, trials: usize, z: f64) -> [f32; 2] {
    if trials == 0 {
        return [0.0, 1.0];
    }
    let n = trials as f64;
    let p = successes as f64 / n;
    let z2 = z * z;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denom;
    [
        (centre - half).max(0.0) as f32,
        (centre + half).min(1.0) as f32,
    ]
}

/// Aggregates of a set of episodes, as CARLA's results printer shows them.
///
/// # Two rules for a collision
///
/// The paper ends an episode on its first collision; CoRL2017 counts the collision and drives
/// on. The evaluation drives by CoRL2017's rule and scores both from the same episodes
/// ([`EpisodeSummary::collision_free_success`]): `successes` and `success_rate` are the paper's
/// rule, which the paper's Straight table and every Straight result here use; the
/// `corl2017_*` fields are CoRL2017's, which CARLA's published tables of all four tasks use.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Aggregate {
    pub episodes: usize,
    /// Goals reached with no collision on the way (the paper's rule).
    pub successes: usize,
    /// Goals reached, collisions or not (CoRL2017's rule).
    #[serde(default)]
    pub corl2017_successes: usize,
    #[serde(default)]
    pub corl2017_success_rate: f32,
    #[serde(default)]
    pub corl2017_success_interval_95: [f32; 2],
    /// Failures that came within [`NEAR_MISS_M`] of the goal.
    #[serde(default)]
    pub near_misses: usize,
    pub success_rate: f32,
    /// The success rate's 95 % confidence interval, [`wilson_interval`]: 25 episodes a weather
    /// cannot tell 92 % from 100 %, and the tables say so beside the rate.
    #[serde(default)]
    pub success_interval_95: [f32; 2],
    /// Mean fraction of the route's distance covered.
    pub average_completion: f32,
    pub km_driven: f32,
    pub offroad_infractions: usize,
    pub otherlane_infractions: usize,
    pub collisions_other: usize,
    pub collisions_vehicles: usize,
    pub collisions_pedestrians: usize,
}

impl Aggregate {
    pub fn of<'a>(eps: impl IntoIterator<Item = &'a EpisodeSummary>) -> Aggregate {
        let mut a = Aggregate::default();
        for e in eps {
            a.episodes += 1;
            a.successes += e.collision_free_success() as usize;
            a.corl2017_successes += e.success as usize;
            a.near_misses += (!e.success && e.closest_to_goal_m < NEAR_MISS_M) as usize;
            a.average_completion += e.completion();
            a.km_driven += e.km_driven;
            a.offroad_infractions += e.offroad_infractions;
            a.otherlane_infractions += e.otherlane_infractions;
            a.collisions_other += e.collisions_other;
            a.collisions_vehicles += e.collisions_vehicles;
            a.collisions_pedestrians += e.collisions_pedestrians;
        }
        if a.episodes > 0 {
            a.success_rate = a.successes as f32 / a.episodes as f32;
            a.success_interval_95 = wilson_interval(a.successes, a.episodes, Z_95);
            a.corl2017_success_rate = a.corl2017_successes as f32 / a.episodes as f32;
            a.corl2017_success_interval_95 =
                wilson_interval(a.corl2017_successes, a.episodes, Z_95);
            a.average_completion /= a.episodes as f32;
        }
        a
    }

    /// Km driven per infraction of a kind; with none, all the km driven (shown as "> km").
    pub fn km_per(&self, count: usize) -> (f32, bool) {
        if count == 0 {
            (self.km_driven, false)
        } else {
            (self.km_driven / count as f32, true)
        }
    }
}

/// Results of a task under a condition: per weather and over all.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ConditionResult {
    pub task: Task,
    pub condition: Condition,
    pub per_weather: Vec<(Weather, Aggregate)>,
    pub all: Aggregate,
}

impl ConditionResult {
    pub fn from_episodes(
        task: Task,
        condition: Condition,
        eps: &[(BenchmarkEpisode, EpisodeSummary)],
    ) -> ConditionResult {
        let per_weather = condition
            .weathers()
            .iter()
            .map(|&w| {
                (
                    w,
                    Aggregate::of(eps.iter().filter(|(b, _)| b.weather == w).map(|(_, s)| s)),
                )
            })
            .collect();
        ConditionResult {
            task,
            condition,
            per_weather,
            all: Aggregate::of(eps.iter().map(|(_, s)| s)),
        }
    }

    /// A Markdown table like CARLA's results printer.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{} / {} ({})",
            self.task.name(),
            self.condition.name(),
            self.condition.town()
        );
        let _ = writeln!(
            s,
            "| weather | success | failed within {NEAR_MISS_M} m of the goal | avg completion | km driven | km/offroad | km/otherlane | km/coll. other | km/coll. vehicle | km/coll. pedestrian |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
        let km = |a: &Aggregate, n: usize| match a.km_per(n) {
            (v, true) => format!("{v:.3}"),
            (v, false) => format!("> {v:.3}"),
        };
        let rows = self
            .per_weather
            .iter()
            .map(|(w, a)| (w.to_string(), a))
            .chain([("all".to_string(), &self.all)]);
        for (name, a) in rows {
            let _ = writeln!(
                s,
                "| {name} | {}/{} ({:.0}%) | {} | {:.3} | {:.3} | {} | {} | {} | {} | {} |",
                a.successes,
                a.episodes,
                100.0 * a.success_rate,
                a.near_misses,
                a.average_completion,
                a.km_driven,
                km(a, a.offroad_infractions),
                km(a, a.otherlane_infractions),
                km(a, a.collisions_other),
                km(a, a.collisions_vehicles),
                km(a, a.collisions_pedestrians),
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_task_has_25_fixed_poses_of_its_kind() {
        for town in TownId::ALL {
            let t = Town::get(town);
            for task in [Task::Straight, Task::OneTurn, Task::Navigation] {
                let p = poses(town, task);
                assert_eq!(p.len(), POSES_PER_TASK);
                for &(a, b) in p {
                    let r = t.plan(a, b).unwrap();
                    assert!(
                        task.accepts(r.turns, r.length_m()),
                        "{town} {} {a}->{b}: {} turns, {} m",
                        task.name(),
                        r.turns,
                        r.length_m()
                    );
                    if task == Task::Straight {
                        let turning = r.path.turning(0.0, r.length_m()).to_degrees();
                        assert!(
                            turning < 45.0,
                            "{town} straight {a}->{b} turns {turning} deg"
                        );
                    }
                }
            }
            assert_eq!(
                poses(town, Task::Navigation),
                poses(town, Task::NavigationDynamic)
            );
        }
    }

    #[test]
    fn the_route_pool_holds_the_poses_and_every_other_route_of_the_task() {
        let t = Town::get(TownId::Town01);
        let pool = route_pool(TownId::Town01, Task::Straight);
        for pose in poses(TownId::Town01, Task::Straight) {
            assert!(pool.contains(pose), "{pose:?} is not in the pool");
        }
        assert!(pool.len() > 20 * POSES_PER_TASK, "{} routes", pool.len());
        let starts: std::collections::BTreeSet<usize> = pool.iter().map(|p| p.0).collect();
        assert!(
            starts.len() > 100,
            "routes start at {} spawn points",
            starts.len()
        );
        for &(a, b) in pool.iter().step_by(7) {
            let r = t.plan(a, b).unwrap();
            assert!(Task::Straight.accepts(r.turns, r.length_m()), "{a}->{b}");
        }
    }

    #[test]
    fn conditions_enumerate_the_corl2017_episodes() {
        assert_eq!(episodes(Task::Straight, Condition::Training).len(), 100);
        assert_eq!(
            episodes(Task::Straight, Condition::NewTownWeather).len(),
            50
        );
        let e = episodes(Task::NavigationDynamic, Condition::NewTown);
        assert!(
            e.iter()
                .all(|x| x.spec.traffic.vehicles == 15 && x.spec.traffic.pedestrians == 50)
        );
        assert!(e.iter().all(|x| Weather::TRAIN.contains(&x.weather)));
    }

    #[test]
    fn tables_are_computed_from_the_episodes() {
        let eps = episodes(Task::Straight, Condition::NewWeather);
        let summaries: Vec<_> = eps
            .iter()
            .enumerate()
            .map(|(i, b)| {
                let s = EpisodeSummary {
                    spec: b.spec,
                    outcome: None,
                    success: i % 5 != 0,
                    steps: 100,
                    time_s: 10.0,
                    return_: 0.0,
                    route_km: 0.1,
                    final_distance_km: if i % 5 != 0 { 0.0 } else { 0.05 },
                    km_driven: 0.1,
                    offroad_infractions: (i == 3) as usize,
                    otherlane_infractions: 0,
                    collisions_vehicles: 0,
                    collisions_pedestrians: 0,
                    collisions_other: 0,
                    mean_lane_offset_m: 0.0,
                    max_lane_offset_m: 0.0,
                    // Of the ten failures, those of even index passed 3 m beside the goal.
                    closest_to_goal_m: match (i % 5, i % 2) {
                        (0, 0) => 3.0,
                        (0, _) => 40.0,
                        _ => 0.5,
                    },
                    closest_to_goal_step: 90,
                    lane_offset_at_closest_m: 0.5,
                };
                (*b, s)
            })
            .collect();
        let r = ConditionResult::from_episodes(Task::Straight, Condition::NewWeather, &summaries);
        assert_eq!(r.all.successes, 40);
        assert!((r.all.success_rate - 0.8).abs() < 1e-6);
        let [lo, hi] = r.all.success_interval_95;
        assert!(lo < 0.8 && 0.8 < hi, "{lo} {hi}");
        assert!((r.all.average_completion - 0.9).abs() < 1e-5);
        assert_eq!(r.per_weather.len(), 2);
        assert!((r.all.km_per(1).0 - 5.0).abs() < 1e-4);
        assert_eq!(r.all.near_misses, 5);
        assert!(
            r.table().contains("| all | 40/50 (80%) | 5 |"),
            "{}",
            r.table()
        );
    }

    #[test]
    fn names_parse_with_clear_errors() {
        assert_eq!("one-turn".parse::<Task>().unwrap(), Task::OneTurn);
        assert_eq!(
            "new-town-weather".parse::<Condition>().unwrap(),
            Condition::NewTownWeather
        );
        assert!(
            "uphill"
                .parse::<Task>()
                .unwrap_err()
                .to_string()
                .contains("expected one of straight")
        );
    }

    #[test]
    fn wilson_interval_matches_its_closed_form_and_stays_in_the_unit_range() {
        // 96 of 100: centre 0.94297, half-width 0.04135 (by hand from the formula).
        let [lo, hi] = wilson_interval(96, 100, Z_95);
        assert!(
            (lo - 0.9016).abs() < 1e-3 && (hi - 0.9843).abs() < 1e-3,
            "{lo} {hi}"
        );
        // At the ends it is one-sided: 25 of 25 is 1 above and 25 / (25 + z^2) below.
        let [lo, hi] = wilson_interval(25, 25, Z_95);
        assert_eq!(hi, 1.0);
        assert!(
            (lo as f64 - 25.0 / (25.0 + Z_95 * Z_95)).abs() < 1e-6,
            "{lo}"
        );
        let [lo, hi] = wilson_interval(0, 25, Z_95);
        assert!(lo.abs() < 1e-6 && (hi as f64 - Z_95 * Z_95 / (25.0 + Z_95 * Z_95)).abs() < 1e-6);
        assert_eq!(wilson_interval(0, 0, Z_95), [0.0, 1.0]);
        // More trials at the same rate narrow it.
        let w = |k, n| {
            let [lo, hi] = wilson_interval(k, n, Z_95);
            hi - lo
        };
        assert!(w(96, 100) < w(24, 25));
    }
}
