//! End-to-end behaviour of the simulator: determinism, the CoRL2017 rules, the expert, weathers.

use sim::benchmark::{self, episodes, poses};
use sim::{
    Action, CameraConfig, Condition, Env, EnvConfig, EpisodeSpec, Expert, NoiseConfig, Outcome,
    SegClass, SimError, Task, TownId, Weather,
};

fn spec(task: Task, town: TownId, pose: usize) -> EpisodeSpec {
    let (start, goal) = poses(town, task)[pose];
    EpisodeSpec {
        start,
        goal,
        traffic: task.traffic(town),
    }
}

fn camera(size: usize) -> EnvConfig {
    EnvConfig {
        camera: Some(CameraConfig::sized(size, size)),
        ..EnvConfig::default()
    }
}

/// Every frame and every pose (x, y, yaw) of a drive.
type Drive = (Vec<Vec<u8>>, Vec<(f32, f32, f32)>);

/// Drives the noisy expert for `steps` steps and returns every frame and pose.
fn drive(seed: u64, steps: usize) -> Drive {
    let mut env = Env::new(EnvConfig {
        weather: Weather::HARD_RAIN_NOON,
        ..camera(48)
    })
    .unwrap();
    env.reset(spec(Task::NavigationDynamic, TownId::Town01, 3), seed)
        .unwrap();
    let mut expert = Expert::new(NoiseConfig::DATA, seed);
    let (mut frames, mut poses) = (vec![env.frame().rgb.clone()], Vec::new());
    for _ in 0..steps {
        if env.done() {
            break;
        }
        let a = expert.act(&env).applied;
        let m = env.step(a).unwrap().measurements;
        frames.push(env.frame().rgb.clone());
        poses.push((m.pose.position.x, m.pose.position.y, m.pose.yaw));
    }
    (frames, poses)
}

#[test]
fn same_seed_same_frames_and_trajectory() {
    let a = drive(11, 150);
    let b = drive(11, 150);
    assert_eq!(a.1, b.1);
    assert!(
        a.0 == b.0,
        "frames differ between two runs with the same seed"
    );
    let c = drive(12, 150);
    assert_ne!(
        a.0, c.0,
        "another seed should move the traffic and the rain"
    );
}

#[test]
fn the_expert_succeeds_on_straight_in_all_four_conditions() {
    for condition in Condition::ALL {
        let mut env = Env::new(EnvConfig {
            town: condition.town(),
            camera: None,
            ..EnvConfig::default()
        })
        .unwrap();
        let mut failures = Vec::new();
        for ep in episodes(Task::Straight, condition) {
            env.set_weather(ep.weather);
            env.reset(ep.spec, ep.seed).unwrap();
            let mut expert = Expert::new(NoiseConfig::OFF, ep.seed);
            while !env.done() {
                let a = expert.act(&env).applied;
                env.step(a).unwrap();
            }
            let s = env.summary().unwrap();
            if !s.success || s.offroad_infractions + s.otherlane_infractions > 0 {
                failures.push((ep.weather, ep.pose, s.outcome));
            }
            // The expert follows the lane's centre: its mean distance from it is small.
            assert!(
                s.mean_lane_offset_m < 0.3 && s.max_lane_offset_m < 1.0,
                "{} pose {}: lane offset mean {} max {}",
                condition.name(),
                ep.pose,
                s.mean_lane_offset_m,
                s.max_lane_offset_m
            );
            // Its success is having come within the radius of the goal.
            assert!(
                s.closest_to_goal_m < sim::env::SUCCESS_RADIUS_M,
                "{} pose {}: closest to the goal {} m",
                condition.name(),
                ep.pose,
                s.closest_to_goal_m
            );
            // It came nearest at its last step, on the lane's centre.
            assert!(
                s.closest_to_goal_step == s.steps && s.lane_offset_at_closest_m < 1.0,
                "{} pose {}: nearest at step {} of {}, {} m off the lane",
                condition.name(),
                ep.pose,
                s.closest_to_goal_step,
                s.steps,
                s.lane_offset_at_closest_m
            );
        }
        assert!(failures.is_empty(), "{}: {failures:?}", condition.name());
    }
}

#[test]
fn the_noisy_expert_drifts_and_recovers() {
    let mut env = Env::new(EnvConfig {
        camera: None,
        ..EnvConfig::default()
    })
    .unwrap();
    let (mut successes, mut max_offset) = (0, 0.0f32);
    for pose in 0..10 {
        env.reset(spec(Task::Navigation, TownId::Town01, pose), pose as u64)
            .unwrap();
        let mut expert = Expert::new(NoiseConfig::DATA, pose as u64);
        while !env.done() {
            let a = expert.act(&env);
            let m = env.step(a.applied).unwrap().measurements;
            max_offset = max_offset.max(m.lane_offset_m.abs());
        }
        successes += env.summary().unwrap().success as usize;
    }
    assert!(successes >= 9, "{successes}/10");
    assert!(
        max_offset > 0.3,
        "noise should push the car off the lane centre ({max_offset} m)"
    );
}

#[test]
fn standing_still_times_out_at_the_corl2017_limit() {
    let mut env = Env::new(EnvConfig {
        camera: None,
        ..EnvConfig::default()
    })
    .unwrap();
    env.reset(spec(Task::Straight, TownId::Town01, 0), 0)
        .unwrap();
    let route_km = env.route().unwrap().length_m() / 1000.0;
    let limit_s = route_km / 10.0 * 3600.0 + 10.0;
    let mut steps = 0;
    let last = loop {
        let r = env.step(Action::new(0.0, -1.0)).unwrap();
        steps += 1;
        if r.terminated || r.truncated {
            break r;
        }
    };
    assert!(last.truncated && !last.terminated);
    assert_eq!(last.outcome, Some(Outcome::TimeOut));
    assert_eq!(steps, (limit_s / sim::DT).ceil() as usize);
    assert!(matches!(
        env.step(Action::default()),
        Err(SimError::EpisodeNotRunning)
    ));
}

#[test]
fn the_return_telescopes_to_eq1_over_the_episode() {
    let mut env = Env::new(EnvConfig {
        camera: None,
        ..EnvConfig::default()
    })
    .unwrap();
    env.reset(spec(Task::OneTurn, TownId::Town01, 2), 0)
        .unwrap();
    let first = *env.measurements().unwrap();
    let mut expert = Expert::new(NoiseConfig::DATA, 5);
    let mut total = 0.0f64;
    while !env.done() {
        let a = expert.act(&env).applied;
        total += env.step(a).unwrap().reward as f64;
    }
    let last = *env.measurements().unwrap();
    let expect = 1000.0 * (first.distance_to_goal_km - last.distance_to_goal_km)
        + 0.05 * (last.speed_kmh - first.speed_kmh)
        - 2.0 * (last.offroad - first.offroad)
        - 2.0 * (last.otherlane - first.otherlane);
    assert!((total - expect as f64).abs() < 0.05, "{total} vs {expect}");
    let s = env.summary().unwrap();
    assert!(s.success && s.final_distance_km < 0.003, "{s:?}");
    assert!((s.return_ as f64 - total).abs() < 0.05);
}

#[test]
fn passing_the_goal_costs_what_reaching_it_earned() {
    // A car that drifts left and passes its goal 25 m ahead more than 2 m off: the planner's
    // distance then jumps to the way round the block, and the reward with it.
    let mut env = Env::new(EnvConfig {
        camera: None,
        steering_pull: 0.0,
        steering_play: 0.0,
        ..EnvConfig::default()
    })
    .unwrap();
    let town = env.town().clone();
    let sps = town.spawn_points();
    let start = (0..sps.len() - 1)
        .find(|&i| sps[i].lane == sps[i + 1].lane)
        .unwrap();
    let spec = EpisodeSpec {
        start,
        goal: start + 1,
        traffic: Default::default(),
    };
    env.reset(spec, 0).unwrap();
    let round_m = town.loop_length(start + 1).unwrap().expect("a way back");
    assert!(round_m > 100.0, "{round_m}");
    let (mut nearest, mut jump) = (f32::INFINITY, None);
    for _ in 0..200 {
        let r = env.step(Action::new(-0.04, 0.4)).unwrap();
        let m = r.measurements;
        nearest = nearest.min(m.goal_distance_m);
        if m.distance_to_goal_km * 1000.0 > 25.0 {
            jump = Some((m.distance_to_goal_km * 1000.0, r.reward));
            break;
        }
        assert!(r.outcome.is_none(), "{:?} at {m:?}", r.outcome);
    }
    let (d, reward) = jump.expect("the distance jumps once the car has passed the goal");
    assert!(
        nearest > 2.0,
        "passed within {nearest} m, which is a success"
    );
    assert!(d > round_m - 10.0 && d <= round_m, "{d} vs {round_m}");
    assert!(reward < -0.9 * (round_m - 10.0), "{reward}");
    assert!(!env.summary().unwrap().success);
}

#[test]
fn driving_into_a_building_is_a_collision_that_ends_the_episode_by_default() {
    for end_on_collision in [true, false] {
        let mut env = Env::new(EnvConfig {
            camera: None,
            end_on_collision,
            ..EnvConfig::default()
        })
        .unwrap();
        env.reset(spec(Task::Straight, TownId::Town01, 0), 0)
            .unwrap();
        let mut hit = None;
        // Turn right off the road, then drive straight on into the buildings.
        for i in 0..300 {
            let r = env
                .step(if i < 12 {
                    Action::new(1.0, 0.6)
                } else {
                    Action::new(0.0, 0.5)
                })
                .unwrap();
            if let Some(c) = r.measurements.collision {
                hit = Some((c, r.outcome));
                break;
            }
        }
        let (c, outcome) = hit.expect("turning right off the road drives into the buildings");
        assert_eq!(c.kind, sim::measure::CollisionKind::Other);
        assert!(c.intensity > 0.0);
        assert_eq!(outcome.is_some(), end_on_collision);
        assert_eq!(env.summary().unwrap().collisions_other, 1);
        if !end_on_collision {
            // The wall holds the car: full throttle for 10 s more moves it barely, and the
            // car against it is one collision, not one a step.
            let at = env.measurements().unwrap().pose.position;
            assert_eq!(env.measurements().unwrap().speed_kmh, 0.0);
            let mut far = 0.0f32;
            for _ in 0..100 {
                let m = env.step(Action::new(0.0, 1.0)).unwrap().measurements;
                far = far.max(m.pose.position.distance(at));
            }
            assert!(far < 0.5, "the car got {far} m past the wall");
            let s = env.summary().unwrap();
            assert_eq!(s.collisions_other, 1);
            assert!(!s.collision_free_success());
        }
    }
}

#[test]
fn bad_input_gives_clear_errors() {
    let mut env = Env::new(EnvConfig {
        camera: None,
        ..EnvConfig::default()
    })
    .unwrap();
    assert!(matches!(
        env.step(Action::default()),
        Err(SimError::EpisodeNotRunning)
    ));
    let err = env
        .reset(
            EpisodeSpec {
                start: 100_000,
                goal: 0,
                traffic: Default::default(),
            },
            0,
        )
        .unwrap_err();
    assert!(
        err.to_string()
            .contains("spawn point 100000 is out of range"),
        "{err}"
    );
    env.reset(spec(Task::Straight, TownId::Town01, 0), 0)
        .unwrap();
    let err = env.step(Action::new(f32::NAN, 0.5)).unwrap_err();
    assert!(err.to_string().contains("steer is NaN"), "{err}");
    assert!(
        Env::new(EnvConfig {
            camera: Some(CameraConfig::sized(2, 2)),
            ..EnvConfig::default()
        })
        .is_err()
    );
}

#[test]
fn camera_height_jitter_moves_the_camera_and_nothing_else() {
    let jittered = |j: f32| {
        Env::new(EnvConfig {
            camera_height_jitter: j,
            ..camera(32)
        })
        .unwrap()
    };
    let (mut fixed, mut moved) = (jittered(0.0), jittered(0.2));
    let mut heights = Vec::new();
    for seed in 0..6 {
        let ep = spec(Task::Straight, TownId::Town01, seed as usize);
        fixed.reset(ep, seed).unwrap();
        moved.reset(ep, seed).unwrap();
        assert_eq!(fixed.camera().unwrap().height_m, 1.4);
        let h = moved.camera().unwrap().height_m;
        assert!((1.12..=1.68).contains(&h), "seed {seed}: camera at {h} m");
        heights.push(h);
        for _ in 0..20 {
            let a = fixed.step(Action::new(0.1, 0.6)).unwrap().measurements;
            let b = moved.step(Action::new(0.1, 0.6)).unwrap().measurements;
            assert_eq!(a.pose, b.pose, "seed {seed}: the jitter moved the car");
        }
        assert_ne!(fixed.frame().rgb, moved.frame().rgb, "seed {seed}");
    }
    heights.dedup();
    assert_eq!(heights.len(), 6, "each seed its own height: {heights:?}");
    moved
        .reset(spec(Task::Straight, TownId::Town01, 0), 0)
        .unwrap();
    assert_eq!(moved.camera().unwrap().height_m, heights[0]);
    let err = refused(EnvConfig {
        camera_height_jitter: 1.0,
        ..camera(32)
    });
    assert!(err.contains("got 1"), "{err}");
}

#[test]
fn material_jitter_recolours_the_town_and_keeps_its_segmentation() {
    let env = |j: f32| {
        Env::new(EnvConfig {
            material_jitter: j,
            segmentation: true,
            ..camera(32)
        })
        .unwrap()
    };
    let (mut plain, mut dressed, mut again) = (env(0.0), env(0.5), env(0.5));
    let ep = spec(Task::Straight, TownId::Town01, 2);
    let mut looks = Vec::new();
    for seed in 0..3 {
        plain.reset(ep, seed).unwrap();
        dressed.reset(ep, seed).unwrap();
        again.reset(ep, seed).unwrap();
        assert_eq!(dressed.frame().rgb, again.frame().rgb, "seed {seed}");
        assert_eq!(plain.segmentation(), dressed.segmentation(), "seed {seed}");
        let d = distance(&plain.frame().rgb, &dressed.frame().rgb);
        assert!(
            d > 3.0,
            "seed {seed}: the materials barely changed ({d:.1})"
        );
        looks.push(dressed.frame().rgb.clone());
    }
    assert_ne!(looks[0], looks[1]);
    // Off, the town looks as it always has.
    let mut default = Env::new(EnvConfig {
        segmentation: true,
        ..camera(32)
    })
    .unwrap();
    default.reset(ep, 2).unwrap();
    assert_eq!(default.frame().rgb, plain.frame().rgb);
}

/// The message of the error `Env::new` must give for a bad `cfg`.
fn refused(cfg: EnvConfig) -> String {
    match Env::new(cfg) {
        Ok(_) => panic!("a bad configuration was accepted"),
        Err(e) => e.to_string(),
    }
}

/// Mean absolute difference per channel (0..255) between two frames.
fn distance(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).abs())
        .sum::<f64>()
        / a.len() as f64
}

#[test]
fn test_weathers_differ_from_every_training_weather() {
    let frames = |w: Weather| -> Vec<u8> {
        let mut env = Env::new(EnvConfig {
            weather: w,
            ..camera(64)
        })
        .unwrap();
        let mut all = Vec::new();
        for pose in [0, 5, 10] {
            env.reset(spec(Task::Straight, TownId::Town01, pose), 1)
                .unwrap();
            all.extend_from_slice(&env.frame().rgb);
        }
        all
    };
    let train: Vec<_> = Weather::TRAIN.iter().map(|&w| (w, frames(w))).collect();
    for &test in &Weather::TEST {
        let t = frames(test);
        for (w, f) in &train {
            let d = distance(&t, f);
            assert!(d > 6.0, "{test} is too close to {w}: {d:.1}");
        }
    }
}

#[test]
fn segmentation_sees_road_sky_and_buildings_where_the_camera_does() {
    let mut env = Env::new(EnvConfig {
        segmentation: true,
        ..camera(64)
    })
    .unwrap();
    env.reset(spec(Task::Straight, TownId::Town02, 4), 0)
        .unwrap();
    let seg = env.segmentation().unwrap();
    let count = |c: SegClass| seg.classes.iter().filter(|&&x| x == c as u8).count();
    assert!(count(SegClass::Road) > 64 * 64 / 5);
    assert!(count(SegClass::Sky) > 64 && count(SegClass::Building) > 64);
    // The bottom row is the road just ahead; the top row is sky or building.
    assert!(seg.classes[63 * 64 + 32] == SegClass::Road as u8);
    assert!([SegClass::Sky as u8, SegClass::Building as u8].contains(&seg.classes[32]));
}

#[test]
fn dynamic_episodes_put_other_road_users_in_view() {
    let mut env = Env::new(EnvConfig {
        segmentation: true,
        ..camera(64)
    })
    .unwrap();
    let mut seen = [0usize; 2];
    for pose in 0..5 {
        env.reset(
            spec(Task::NavigationDynamic, TownId::Town01, pose),
            pose as u64,
        )
        .unwrap();
        let mut expert = Expert::new(NoiseConfig::OFF, 0);
        for _ in 0..200 {
            if env.done() {
                break;
            }
            let a = expert.act(&env).applied;
            env.step(a).unwrap();
            let seg = env.segmentation().unwrap();
            seen[0] += seg
                .classes
                .iter()
                .filter(|&&c| c == SegClass::Vehicle as u8)
                .count();
            seen[1] += seg
                .classes
                .iter()
                .filter(|&&c| c == SegClass::Pedestrian as u8)
                .count();
        }
    }
    assert!(
        seen[0] > 100 && seen[1] > 10,
        "vehicle and pedestrian pixels seen: {seen:?}"
    );
    assert_eq!(benchmark::POSES_PER_TASK, 25);
}

#[test]
fn driving_blind_straight_ahead_fails_most_straight_episodes() {
    // The steering pull and play mean that no fixed action reaches the goal: the camera matters.
    let mut env = Env::new(EnvConfig {
        camera: None,
        ..EnvConfig::default()
    })
    .unwrap();
    let mut successes = 0;
    for ep in episodes(Task::Straight, Condition::Training)
        .into_iter()
        .take(25)
    {
        env.reset(ep.spec, ep.seed).unwrap();
        while !env.done() {
            env.step(Action::new(0.0, 0.4)).unwrap();
        }
        successes += env.summary().unwrap().success as usize;
    }
    assert!(
        successes <= 8,
        "{successes}/25 reached the goal without steering"
    );
}

#[test]
fn a_view_in_another_weather_shows_the_same_moment_in_its_light() {
    let mut env = Env::new(EnvConfig {
        weather: Weather::CLEAR_SUNSET,
        ..camera(48)
    })
    .unwrap();
    assert!(env.view_in(Weather::CLEAR_NOON).is_none(), "no episode yet");
    env.reset(spec(Task::NavigationDynamic, TownId::Town02, 4), 9)
        .unwrap();
    let mut expert = Expert::new(NoiseConfig::DATA, 9);
    for _ in 0..30 {
        let a = expert.act(&env).applied;
        env.step(a).unwrap();
    }
    let before = (env.frame().rgb.clone(), *env.measurements().unwrap());
    // In its own weather the view is the frame the episode shows, rain streaks and all.
    assert_eq!(env.view_in(Weather::CLEAR_SUNSET).unwrap().rgb, before.0);
    let noon = env.view_in(Weather::CLEAR_NOON).unwrap();
    assert_ne!(noon.rgb, before.0, "the light changes the picture");
    // The same moment in the same light, twice; and the episode did not move.
    assert_eq!(env.view_in(Weather::CLEAR_NOON).unwrap().rgb, noon.rgb);
    assert_eq!(env.frame().rgb, before.0);
    assert_eq!(*env.measurements().unwrap(), before.1);
    // Without a camera there is nothing to view.
    let mut blind = Env::new(EnvConfig {
        camera: None,
        ..EnvConfig::default()
    })
    .unwrap();
    blind
        .reset(spec(Task::Straight, TownId::Town01, 0), 1)
        .unwrap();
    assert!(blind.view_in(Weather::CLEAR_NOON).is_none());
}

#[test]
fn the_pavement_blend_draws_only_the_pavement_nearer_the_asphalt() {
    let env = |blend: f32| {
        Env::new(EnvConfig {
            pavement_blend: blend,
            weather: Weather::CLEAR_NOON,
            segmentation: true,
            ..camera(64)
        })
        .unwrap()
    };
    let ep = spec(Task::Straight, TownId::Town01, 2);
    let (road, pavement) = (sim::SegClass::Road as u8, sim::SegClass::Sidewalk as u8);
    let (mut plain, mut blended, mut again) = (env(0.0), env(1.0), env(1.0));
    let mut gaps = Vec::new();
    for seed in 0..8 {
        plain.reset(ep, seed).unwrap();
        blended.reset(ep, seed).unwrap();
        again.reset(ep, seed).unwrap();
        assert_eq!(blended.frame().rgb, again.frame().rgb, "seed {seed}");
        let classes = &plain.segmentation().unwrap().classes;
        assert_eq!(classes, &blended.segmentation().unwrap().classes);
        let (p, b) = (&plain.frame().rgb, &blended.frame().rgb);
        // Mean brightness of the road and of the pavement, in each drawing.
        let mean = |f: &[u8], class: u8| {
            let px: Vec<f64> = classes
                .iter()
                .enumerate()
                .filter(|&(_, &c)| c == class)
                .map(|(i, _)| {
                    f[3 * i..3 * i + 3]
                        .iter()
                        .map(|&v| f64::from(v))
                        .sum::<f64>()
                        / 3.0
                })
                .collect();
            px.iter().sum::<f64>() / px.len().max(1) as f64
        };
        for (i, &c) in classes.iter().enumerate() {
            if c != pavement {
                assert_eq!(
                    p[3 * i..3 * i + 3],
                    b[3 * i..3 * i + 3],
                    "seed {seed}: pixel {i}"
                );
            }
        }
        assert_eq!(mean(p, road), mean(b, road));
        gaps.push((
            mean(p, pavement) - mean(p, road),
            mean(b, pavement) - mean(b, road),
        ));
    }
    // Town01's pavement stands well above its asphalt; blended, never further and mostly much
    // nearer (u is uniform in [0, 1], the kerb stone keeps its colour).
    assert!(
        gaps.iter().all(|&(p, b)| p > 40.0 && b <= p + 1e-9),
        "{gaps:?}"
    );
    assert!(
        gaps.iter().filter(|&&(p, b)| b < 0.6 * p).count() >= 3,
        "{gaps:?}"
    );
    let err = refused(EnvConfig {
        pavement_blend: 1.5,
        ..camera(32)
    });
    assert!(err.contains("got 1.5"), "{err}");
}
