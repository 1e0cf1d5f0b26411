//! The lane estimated from the simulator's own segmentation, checked against the simulator's
//! true lane offset while the expert drives Town01's Straight poses with its data noise (so the
//! car drifts off the centre and back).

use modular::{Projection, lane};
use sim::traffic::TrafficConfig;
use sim::{
    CameraConfig, Command, Env, EnvConfig, EpisodeSpec, Expert, NoiseConfig, Task, TownId, Weather,
};

#[test]
fn the_lane_estimate_is_within_0_3_m_of_the_true_centre_on_straight_roads() {
    let cam = CameraConfig::sized(128, 128);
    let proj = Projection::new(&cam);
    let (mut errors, mut missing) = (Vec::new(), 0);
    for (k, &(start, goal)) in sim::benchmark::poses(TownId::Town01, Task::Straight)
        .iter()
        .enumerate()
    {
        let mut env = Env::new(EnvConfig {
            town: TownId::Town01,
            weather: Weather::TRAIN[k % 4],
            camera: Some(cam.clone()),
            segmentation: true,
            ..EnvConfig::default()
        })
        .unwrap();
        let spec = EpisodeSpec {
            start,
            goal,
            traffic: TrafficConfig::default(),
        };
        env.reset(spec, k as u64).unwrap();
        let mut expert = Expert::new(NoiseConfig::DATA, k as u64);
        let mut width = 7.2;
        while !env.done() {
            let m = *env.measurements().unwrap();
            let estimate = lane::estimate(&proj.view(env.segmentation().unwrap()), width);
            if let Some(l) = &estimate {
                width = l.road_width_m;
            }
            // On straight road as far as the view reaches: between junctions (the planner's
            // command leaves "follow the lane" 20 m before one), and short of the route's
            // end, where the road may bend beyond the goal.
            if m.command == Command::LaneFollow && m.goal_distance_m > 26.0 {
                match estimate {
                    Some(l) => errors.push((l.offset_m() - m.lane_offset_m).abs()),
                    None => missing += 1,
                }
            }
            env.step(expert.act(&env).applied).unwrap();
        }
    }
    errors.sort_by(f32::total_cmp);
    let n = errors.len();
    assert!(
        n > 2000 && missing == 0,
        "{n} steps estimated, {missing} without an estimate"
    );
    assert!(errors[n - 1] < 0.3, "the worst error {} m", errors[n - 1]);
}
